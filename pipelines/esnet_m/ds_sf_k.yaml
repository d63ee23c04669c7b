# ESNet-M version of ../ds_sf_k.yaml: the same schedule, the occlusion-aware model.
extends: ../ds_sf_k.yaml
name: esnet_m_ds_sf_k
model: {arch: esnet_m}
