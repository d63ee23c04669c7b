# The paper's best schedule, SF*+SF+DS+K: unsupervised pre-training on Scene Flow first.
extends: ../base/demo.yaml
name: demo_sf_ds_k
stages:
  sf_pre: {kind: pretrain, data: "sf:train", val: "sf:test", iterations: 150, batch_size: 4, crop: [128, 256]}
  sf: {kind: train, from: sf_pre, data: "sf:train", val: "sf:test", preset: quick, iterations_per_round: 400}
  ds: {kind: train, from: sf, data: "ds:train", val: "ds:test", preset: quick, iterations_per_round: 400}
  k: {kind: finetune, from: ds, data: "k:train", preset: quick, iterations_per_round: 200, lr: 5.0e-4}
  k_val: {kind: evaluate, from: k, data: "k:val"}
