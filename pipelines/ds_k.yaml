# DS+K: DrivingStereo (4 rounds), then KITTI fine-tuning.
extends: base/paper.yaml
name: esnet_ds_k
stages:
  ds: {kind: train, data: "ds:train", val: "ds:test", preset: drivingstereo, crop: [256, 768], batch_size: 16}
  k: {kind: finetune, from: ds, data: "k:train", crop: [256, 512]}  # the kitti preset: batch 8, as kitti_finetune.py
  k_val: {kind: evaluate, from: k, data: "k:val"}
