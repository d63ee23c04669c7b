# A candidate of ../demo.yaml (orchestrate search): DS+SF+K; its `ds` stage is ds_k.yaml's.
extends: ../../base/demo.yaml
name: search_ds_sf_k
stages:
  ds: {kind: train, data: "ds:train", val: "ds:test", preset: quick, iterations_per_round: 300}
  sf: {kind: train, from: ds, data: "sf:train", val: "sf:test", preset: quick, iterations_per_round: 300}
  k: {kind: finetune, from: sf, data: "k:train", preset: quick, iterations_per_round: 150, lr: 5.0e-4}
  k_val: {kind: evaluate, from: k, data: "k:val"}
