# Table III: ESNet, schedule SF+DS+K, validated on synthetic KITTI's 20-image split.
extends: ../../base.yaml
name: study_esnet_sf_ds_k
model: {arch: esnet}
stages:
  sf: {kind: train, data: "sf:train", preset: sceneflow, iterations_per_round: 25, lr: 5.0e-4, batch_size: 4, crop: [128, 256]}
  ds: {kind: train, from: sf, data: "ds:train", preset: drivingstereo, iterations_per_round: 25, lr: 5.0e-4, batch_size: 4, crop: [128, 256]}
  k: {kind: finetune, from: ds, data: "k:train", iterations_per_round: 20, lr: 1.0e-4, batch_size: 4, crop: [128, 256]}
  k_val: {kind: evaluate, from: k, data: "k:val", visualize: 4}
