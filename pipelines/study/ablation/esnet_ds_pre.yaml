# Table II: ESNet on synthetic DrivingStereo, after unsupervised pre-training on the same data.
extends: ../base.yaml
name: study_esnet_ds_pre
model: {arch: esnet}
stages:
  ds_pre: {kind: pretrain, data: "ds:train", iterations: 300, lr: 5.0e-4, batch_size: 4, crop: [128, 256]}
  ds: {kind: train, from: ds_pre, data: "ds:train", preset: quick, iterations_per_round: 500}
  ds_test: {kind: evaluate, from: ds, data: "ds:test", visualize: 4}
