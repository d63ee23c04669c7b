# The paper's best schedule, SF*+SF+DS+K: unsupervised pre-training on Scene Flow first.
extends: ../base/demo.yaml
name: demo_sf_ds_k
stages:
  sf_pre: {kind: pretrain, data: "sf:train", val: "sf:test", iterations: 150, batch_size: 4, crop: [128, 256]}
  sf: {kind: train, from: sf_pre, data: "sf:train", val: "sf:test", preset: sceneflow, iterations_per_round: 50, batch_size: 4, crop: [128, 256]}
  ds: {kind: train, from: sf, data: "ds:train", val: "ds:test", preset: drivingstereo, iterations_per_round: 50, batch_size: 4, crop: [128, 256]}
  k: {kind: finetune, from: ds, data: "k:train", iterations_per_round: 40, batch_size: 4, crop: [128, 256]}
  k_val: {kind: evaluate, from: k, data: "k:val"}
