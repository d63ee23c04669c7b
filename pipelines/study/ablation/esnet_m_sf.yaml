# Table II: ESNet-M on synthetic Scene Flow, supervised only.
extends: ../base.yaml
name: study_esnet_m_sf
model: {arch: esnet_m}
stages:
  sf: {kind: train, data: "sf:train", preset: quick, iterations_per_round: 500}
  sf_test: {kind: evaluate, from: sf, data: "sf:test", visualize: 4}
