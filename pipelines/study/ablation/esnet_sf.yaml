# Table II: ESNet on synthetic Scene Flow, supervised only.
extends: ../base.yaml
name: study_esnet_sf
model: {arch: esnet}
stages:
  sf: {kind: train, data: "sf:train", preset: quick, iterations_per_round: 500}
  sf_test: {kind: evaluate, from: sf, data: "sf:test", visualize: 4}
