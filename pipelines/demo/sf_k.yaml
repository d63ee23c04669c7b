extends: ../base/demo.yaml
name: demo_sf_k
stages:
  sf: {kind: train, data: "sf:train", val: "sf:test", preset: quick, iterations_per_round: 400}
  k: {kind: finetune, from: sf, data: "k:train", preset: quick, iterations_per_round: 200, lr: 5.0e-4}
  k_val: {kind: evaluate, from: k, data: "k:val"}
