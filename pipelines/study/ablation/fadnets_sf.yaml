# Table II: FADNetS on synthetic Scene Flow, supervised only.
extends: ../base.yaml
name: study_fadnets_sf
model: {arch: fadnets}
stages:
  sf: {kind: train, data: "sf:train", preset: quick, iterations_per_round: 500}
  sf_test: {kind: evaluate, from: sf, data: "sf:test", visualize: 4}
