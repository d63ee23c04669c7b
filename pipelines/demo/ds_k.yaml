extends: ../base/demo.yaml
name: demo_ds_k
stages:
  ds: {kind: train, data: "ds:train", val: "ds:test", preset: quick, iterations_per_round: 400}
  k: {kind: finetune, from: ds, data: "k:train", preset: quick, iterations_per_round: 200, lr: 5.0e-4}
  k_val: {kind: evaluate, from: k, data: "k:val"}
