# Table II: FADNetS on synthetic Scene Flow, supervised only.
extends: ../base.yaml
name: study_fadnets_sf
model: {arch: fadnets}
stages:
  sf: {kind: train, data: "sf:train", preset: sceneflow, iterations_per_round: 25, lr: 5.0e-4, batch_size: 4, crop: [128, 256]}
  sf_test: {kind: evaluate, from: sf, data: "sf:test", visualize: 4}
