# Table II's classical row on synthetic Scene Flow's test split; 80 disparities cover its range (up to ~60 px).
extends: ../base.yaml
name: study_sgbm_sf
stages:
  sf_test: {kind: evaluate, method: sgbm, sgbm: {num_disparities: 80}, data: "sf:test", visualize: 4}
