# Table III's classical row: OpenCV StereoSGBM (esnet.classical's parameters, MODE_HH, holes filled) on synthetic
# KITTI's 20 validation pairs; 64 disparities cover that world's range (up to ~30 px at 448 px wide).
extends: ../base.yaml
name: study_sgbm_k
stages:
  k_val: {kind: evaluate, method: sgbm, sgbm: {num_disparities: 64}, data: "k:val", visualize: 4}
