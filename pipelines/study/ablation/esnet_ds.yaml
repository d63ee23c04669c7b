# Table II: ESNet on synthetic DrivingStereo, supervised only.
extends: ../base.yaml
name: study_esnet_ds
model: {arch: esnet}
stages:
  ds: {kind: train, data: "ds:train", preset: drivingstereo, iterations_per_round: 25, lr: 5.0e-4, batch_size: 4, crop: [128, 256]}
  ds_test: {kind: evaluate, from: ds, data: "ds:test", visualize: 4}
