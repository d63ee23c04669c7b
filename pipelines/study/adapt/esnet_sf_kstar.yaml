# Unsupervised adaptation: the same Scene Flow network, then 200 `pretrain` iterations on synthetic KITTI's training
# images (photometric loss plus StereoSGBM's confident matches, the adaptation defaults; its ground truth is never
# read: the pairs kind of a user's own footage works the same way), batch 1, then scored on the validation pairs.
# Compare with esnet_sf_k0.yaml (schedule SF+K*).
extends: ../base.yaml
name: study_esnet_sf_kstar
model: {arch: esnet}
stages:
  sf: {kind: train, data: "sf:train", preset: quick, iterations_per_round: 500}
  k_pre: {kind: pretrain, from: sf, data: "k:train", iterations: 200, batch_size: 1, crop: [128, 384]}
  k_val: {kind: evaluate, from: k_pre, data: "k:val", visualize: 4}
