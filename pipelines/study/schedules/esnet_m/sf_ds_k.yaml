# Table III: ESNet-M, schedule SF+DS+K, validated on synthetic KITTI's 20-image split.
extends: ../../base.yaml
name: study_esnet_m_sf_ds_k
model: {arch: esnet_m}
stages:
  sf: {kind: train, data: "sf:train", preset: quick, iterations_per_round: 500}
  ds: {kind: train, from: sf, data: "ds:train", preset: quick, iterations_per_round: 500}
  k: {kind: finetune, from: ds, data: "k:train", preset: quick, iterations_per_round: 1200}
  k_val: {kind: evaluate, from: k, data: "k:val", visualize: 4}
