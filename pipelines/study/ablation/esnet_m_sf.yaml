# Table II: ESNet-M on synthetic Scene Flow, supervised only.
extends: ../base.yaml
name: study_esnet_m_sf
model: {arch: esnet_m}
stages:
  sf: {kind: train, data: "sf:train", preset: sceneflow, iterations_per_round: 25, lr: 5.0e-4, batch_size: 4, crop: [128, 256]}
  sf_test: {kind: evaluate, from: sf, data: "sf:test", visualize: 4}
