# Table II: FADNetS on synthetic Scene Flow, after unsupervised pre-training on the same data.
extends: ../base.yaml
name: study_fadnets_sf_pre
model: {arch: fadnets}
stages:
  sf_pre: {kind: pretrain, data: "sf:train", iterations: 300, lr: 5.0e-4, batch_size: 4, crop: [128, 256]}
  sf: {kind: train, from: sf_pre, data: "sf:train", preset: quick, iterations_per_round: 500}
  sf_test: {kind: evaluate, from: sf, data: "sf:test", visualize: 4}
