# A candidate of ../demo.yaml (orchestrate search): SF+DS+K; its `sf` stage is sf_k.yaml's.
extends: ../../base/demo.yaml
name: search_sf_ds_k
stages:
  sf: {kind: train, data: "sf:train", val: "sf:test", preset: quick, iterations_per_round: 300}
  ds: {kind: train, from: sf, data: "ds:train", val: "ds:test", preset: quick, iterations_per_round: 300}
  k: {kind: finetune, from: ds, data: "k:train", preset: quick, iterations_per_round: 150, lr: 5.0e-4}
  k_val: {kind: evaluate, from: k, data: "k:val"}
