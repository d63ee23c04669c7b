extends: ../base/demo.yaml
name: demo_ds_k
stages:
  ds: {kind: train, data: "ds:train", val: "ds:test", preset: drivingstereo, iterations_per_round: 50, batch_size: 4, crop: [128, 256]}
  k: {kind: finetune, from: ds, data: "k:train", iterations_per_round: 40, batch_size: 4, crop: [128, 256]}
  k_val: {kind: evaluate, from: k, data: "k:val"}
