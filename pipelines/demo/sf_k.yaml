extends: ../base/demo.yaml
name: demo_sf_k
stages:
  sf: {kind: train, data: "sf:train", val: "sf:test", preset: sceneflow, iterations_per_round: 50, batch_size: 4, crop: [128, 256]}
  k: {kind: finetune, from: sf, data: "k:train", iterations_per_round: 40, batch_size: 4, crop: [128, 256]}
  k_val: {kind: evaluate, from: k, data: "k:val"}
