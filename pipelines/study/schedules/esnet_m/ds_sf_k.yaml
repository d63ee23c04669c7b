# Table III: ESNet-M, schedule DS+SF+K, validated on synthetic KITTI's 20-image split.
extends: ../../base.yaml
name: study_esnet_m_ds_sf_k
model: {arch: esnet_m}
stages:
  ds: {kind: train, data: "ds:train", preset: drivingstereo, iterations_per_round: 25, lr: 5.0e-4, batch_size: 4, crop: [128, 256]}
  sf: {kind: train, from: ds, data: "sf:train", preset: sceneflow, iterations_per_round: 25, lr: 5.0e-4, batch_size: 4, crop: [128, 256]}
  k: {kind: finetune, from: sf, data: "k:train", iterations_per_round: 20, lr: 1.0e-4, batch_size: 4, crop: [128, 256]}
  k_val: {kind: evaluate, from: k, data: "k:val", visualize: 4}
