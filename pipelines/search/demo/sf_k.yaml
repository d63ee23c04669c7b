# A candidate of ../demo.yaml (orchestrate search): the demo world's SF+K, at 300 / 150 iterations.
extends: ../../base/demo.yaml
name: search_sf_k
stages:
  sf: {kind: train, data: "sf:train", val: "sf:test", preset: quick, iterations_per_round: 300}
  k: {kind: finetune, from: sf, data: "k:train", preset: quick, iterations_per_round: 150, lr: 5.0e-4}
  k_val: {kind: evaluate, from: k, data: "k:val"}
