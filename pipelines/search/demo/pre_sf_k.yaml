# A candidate of ../demo.yaml (orchestrate search): SF*+SF+K, unsupervised pre-training on Scene Flow first.
extends: ../../base/demo.yaml
name: search_pre_sf_k
stages:
  sf_pre: {kind: pretrain, data: "sf:train", val: "sf:test", iterations: 100, batch_size: 4, crop: [128, 256]}
  sf: {kind: train, from: sf_pre, data: "sf:train", val: "sf:test", preset: quick, iterations_per_round: 300}
  k: {kind: finetune, from: sf, data: "k:train", preset: quick, iterations_per_round: 150, lr: 5.0e-4}
  k_val: {kind: evaluate, from: k, data: "k:val"}
