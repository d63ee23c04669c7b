# Table III: ESNet, schedule DS+SF+K, validated on synthetic KITTI's 20-image split.
extends: ../../base.yaml
name: study_esnet_ds_sf_k
model: {arch: esnet}
stages:
  ds: {kind: train, data: "ds:train", preset: quick, iterations_per_round: 500}
  sf: {kind: train, from: ds, data: "sf:train", preset: quick, iterations_per_round: 500}
  k: {kind: finetune, from: sf, data: "k:train", preset: quick, iterations_per_round: 1200}
  k_val: {kind: evaluate, from: k, data: "k:val", visualize: 4}
