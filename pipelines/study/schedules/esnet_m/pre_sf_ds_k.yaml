# Table III, extra row: ESNet-M with the product's full recipe SF*+SF+DS+K (pipelines/sf_ds_k.yaml), validated on synthetic KITTI.
extends: ../../base.yaml
name: study_esnet_m_pre_sf_ds_k
model: {arch: esnet_m}
stages:
  sf_pre: {kind: pretrain, data: "sf:train", iterations: 300, lr: 5.0e-4, batch_size: 4, crop: [128, 256]}
  sf: {kind: train, from: sf_pre, data: "sf:train", preset: quick, iterations_per_round: 500}
  ds: {kind: train, from: sf, data: "ds:train", preset: quick, iterations_per_round: 500}
  k: {kind: finetune, from: ds, data: "k:train", preset: quick, iterations_per_round: 1200}
  k_val: {kind: evaluate, from: k, data: "k:val", visualize: 4}
