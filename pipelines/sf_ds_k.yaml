# SF*+SF+DS+K, the paper's best schedule: unsupervised photometric pre-training on Scene Flow (30 epochs), then
# Scene Flow, DrivingStereo and KITTI supervised training.
extends: base/paper.yaml
name: esnet_sf_ds_k
stages:
  sf_pre: {kind: pretrain, data: "sf:train", epochs: 30, crop: [384, 768], batch_size: 16}
  sf: {kind: train, from: sf_pre, data: "sf:train", val: "sf:test", preset: sceneflow, crop: [384, 768], batch_size: 16}
  ds: {kind: train, from: sf, data: "ds:train", val: "ds:test", preset: drivingstereo, crop: [256, 768], batch_size: 16}
  k: {kind: finetune, from: ds, data: "k:train", crop: [256, 512]}  # the kitti preset: batch 8, as kitti_finetune.py
  k_val: {kind: evaluate, from: k, data: "k:val"}
