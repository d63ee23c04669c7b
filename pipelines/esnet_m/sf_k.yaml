# ESNet-M version of ../sf_k.yaml: the same schedule, the occlusion-aware model.
extends: ../sf_k.yaml
name: esnet_m_sf_k
model: {arch: esnet_m}
