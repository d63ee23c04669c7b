# A candidate of ../demo.yaml (orchestrate search): DS+K.
extends: ../../base/demo.yaml
name: search_ds_k
stages:
  ds: {kind: train, data: "ds:train", val: "ds:test", preset: quick, iterations_per_round: 300}
  k: {kind: finetune, from: ds, data: "k:train", preset: quick, iterations_per_round: 150, lr: 5.0e-4}
  k_val: {kind: evaluate, from: k, data: "k:val"}
