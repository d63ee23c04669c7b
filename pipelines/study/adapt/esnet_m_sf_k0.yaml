# Adaptation baseline: esnet_m trained on synthetic Scene Flow only (the Table III sf stage), scored zero-shot on
# synthetic KITTI's validation pairs.
extends: ../base.yaml
name: study_esnet_m_sf_k0
model: {arch: esnet_m}
stages:
  sf: {kind: train, data: "sf:train", preset: quick, iterations_per_round: 500}
  k_val: {kind: evaluate, from: sf, data: "k:val", visualize: 4}
