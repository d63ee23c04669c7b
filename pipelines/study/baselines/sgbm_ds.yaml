# Table II's classical row on synthetic DrivingStereo's test split (80 disparities, as for Scene Flow).
extends: ../base.yaml
name: study_sgbm_ds
stages:
  ds_test: {kind: evaluate, method: sgbm, sgbm: {num_disparities: 80}, data: "ds:test", visualize: 4}
