# DS+SF+K: shares its DrivingStereo stage with ds_k.yaml (same key: computed once).
extends: base/paper.yaml
name: esnet_ds_sf_k
stages:
  ds: {kind: train, data: "ds:train", val: "ds:test", preset: drivingstereo, crop: [256, 768], batch_size: 16}
  sf: {kind: train, from: ds, data: "sf:train", val: "sf:test", preset: sceneflow, crop: [384, 768], batch_size: 16}
  k: {kind: finetune, from: sf, data: "k:train", crop: [256, 512]}  # the kitti preset: batch 8, as kitti_finetune.py
  k_val: {kind: evaluate, from: k, data: "k:val"}
