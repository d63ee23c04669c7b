# Its `ds` stage has the same key as demo/ds_k.yaml's: run after it, the stage is reused.
extends: ../base/demo.yaml
name: demo_ds_sf_k
stages:
  ds: {kind: train, data: "ds:train", val: "ds:test", preset: drivingstereo, iterations_per_round: 50, batch_size: 4, crop: [128, 256]}
  sf: {kind: train, from: ds, data: "sf:train", val: "sf:test", preset: sceneflow, iterations_per_round: 50, batch_size: 4, crop: [128, 256]}
  k: {kind: finetune, from: sf, data: "k:train", iterations_per_round: 40, batch_size: 4, crop: [128, 256]}
  k_val: {kind: evaluate, from: k, data: "k:val"}
