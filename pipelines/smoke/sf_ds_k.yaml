# Shares its `sf` stage with sf_k.yaml: run after it, that stage is reused, not retrained.
extends: ../base/smoke.yaml
name: smoke_sf_ds_k
stages:
  sf: {kind: train, data: "sf:train", val: "sf:test", batch_size: 2, crop: [64, 128],
       rounds: [{weights: [0.6, 0.3, 0.1, 0, 0, 0, 0], iterations: 6}, {weights: [1, 0, 0, 0, 0, 0, 0], iterations: 4}]}
  ds: {kind: train, from: sf, data: "ds:train", val: "ds:test", batch_size: 2, crop: [64, 128], preset: drivingstereo,
       iterations_per_round: 2}
  k: {kind: finetune, from: ds, data: "k:train", batch_size: 2, crop: [64, 128], iterations_per_round: 3}
  k_val: {kind: evaluate, from: k, data: "k:val", visualize: 1}
