# ESNet-M version of ../ds_k.yaml: the same schedule, the occlusion-aware model.
extends: ../ds_k.yaml
name: esnet_m_ds_k
model: {arch: esnet_m}
