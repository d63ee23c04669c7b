# SF+K: Scene Flow (4 rounds), then KITTI fine-tuning; validated on the authors' 20-image KITTI split.
extends: base/paper.yaml
name: esnet_sf_k
stages:
  sf: {kind: train, data: "sf:train", val: "sf:test", preset: sceneflow, crop: [384, 768], batch_size: 16}
  k: {kind: finetune, from: sf, data: "k:train", crop: [256, 512]}  # the kitti preset: batch 8, as kitti_finetune.py
  k_val: {kind: evaluate, from: k, data: "k:val"}
