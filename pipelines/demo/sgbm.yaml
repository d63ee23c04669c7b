# The classical baseline beside the demo's networks: OpenCV's StereoSGBM (MODE_HH, esnet.classical's reference
# parameters, holes filled; 64 disparities cover this world) on the KITTI validation pairs the demo schedules
# evaluate on. No training.
extends: ../base/demo.yaml
name: demo_sgbm
stages:
  k_val: {kind: evaluate, method: sgbm, sgbm: {num_disparities: 64}, data: "k:val"}
