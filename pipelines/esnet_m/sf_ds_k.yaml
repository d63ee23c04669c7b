# ESNet-M version of ../sf_ds_k.yaml: the same schedule, the occlusion-aware model.
extends: ../sf_ds_k.yaml
name: esnet_m_sf_ds_k
model: {arch: esnet_m}
