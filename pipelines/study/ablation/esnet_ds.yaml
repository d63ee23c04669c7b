# Table II: ESNet on synthetic DrivingStereo, supervised only.
extends: ../base.yaml
name: study_esnet_ds
model: {arch: esnet}
stages:
  ds: {kind: train, data: "ds:train", preset: quick, iterations_per_round: 500}
  ds_test: {kind: evaluate, from: ds, data: "ds:test", visualize: 4}
