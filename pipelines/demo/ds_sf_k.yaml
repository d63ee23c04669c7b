# Its `ds` stage has the same key as demo/ds_k.yaml's: run after it, the stage is reused.
extends: ../base/demo.yaml
name: demo_ds_sf_k
stages:
  ds: {kind: train, data: "ds:train", val: "ds:test", preset: quick, iterations_per_round: 400}
  sf: {kind: train, from: ds, data: "sf:train", val: "sf:test", preset: quick, iterations_per_round: 400}
  k: {kind: finetune, from: sf, data: "k:train", preset: quick, iterations_per_round: 200, lr: 5.0e-4}
  k_val: {kind: evaluate, from: k, data: "k:val"}
