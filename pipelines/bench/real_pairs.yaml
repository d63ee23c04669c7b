# Stereo pairs of your own with ground truth (a `pairs` folder: left/, right/, disparity/): the time-to-accuracy
# ESNet zero-shot, StereoSGBM beside it, then the same network after 200 `pretrain` iterations on those pairs'
# images (crop 256x512, batch 1, from the pipeline's last training stage; the adaptation defaults: BatchNorm
# frozen, photometric loss plus StereoSGBM's confident matches; the stage never reads the disparity files), scored
# again; `*_refined`: both networks again refined by the local match and the median; `*_sgm`: as `orchestrate
# predict` answers by default (semi-global matching around the network's map, then the median). In the workspace
# of `orchestrate run pipelines/bench/time_to_accuracy.yaml`, its `sf` stage is reused.
#
#   PAIRS_ROOT=/path/to/pairs orchestrate run pipelines/bench/real_pairs.yaml
#   orchestrate compare pipelines/bench/real_pairs.yaml --metric real_zero/epe --metric real_adapted/epe \
#     --metric real_zero_refined/epe --metric real_adapted_refined/epe --metric real_sgbm/epe \
#     --metric real_zero/bad2 --metric real_adapted/bad2 --metric real_zero_refined/bad2 \
#     --metric real_adapted_refined/bad2 --metric real_sgbm/bad2 --metric real_zero_sgm/epe \
#     --metric real_adapted_sgm/epe --metric real_zero_sgm/bad2 --metric real_adapted_sgm/bad2
#
# Large disparities: the network's max_disp is 192 px; StereoSGBM searches 128 unless told
# (`--set stages.real_sgbm.sgbm.num_disparities=256`). `--set model.arch=esnet_m` runs the ESNet-M twin.
extends: time_to_accuracy.yaml
name: real_pairs
experiment: real-pairs
datasets:
  real: {kind: pairs, root: "${PAIRS_ROOT:-data/pairs}"}
stages:
  real_zero: {kind: evaluate, from: sf, data: real, visualize: 4, scale: auto}
  real_sgbm: {kind: evaluate, method: sgbm, data: real, visualize: 4}
  real_pre: {kind: pretrain, from: sf, data: real, iterations: 200, batch_size: 1, crop: [256, 512]}
  real_adapted: {kind: evaluate, from: real_pre, data: real, visualize: 4, scale: auto}
  # Both networks' predictions again, each pixel matched within 8 px of itself, then through the left-view-guided
  # weighted median of radius 7, both twice over (esnet.refine; px of the views the network saw;
  # docs/benchmarks.md "Session 17", "Session 18").
  real_zero_refined: {kind: evaluate, from: sf, data: real, visualize: 4, scale: auto, refine: 7, match: 8, passes: 2}
  real_adapted_refined:
    {kind: evaluate, from: real_pre, data: real, visualize: 4, scale: auto, refine: 7, match: 8, passes: 2}
  # As `orchestrate predict` answers by default since session 19: semi-global matching of the views around each
  # network's map (esnet.sgm), then the median of radius 7.
  real_zero_sgm: {kind: evaluate, from: sf, data: real, visualize: 4, scale: auto, refine: 7, sgm: true}
  real_adapted_sgm: {kind: evaluate, from: real_pre, data: real, visualize: 4, scale: auto, refine: 7, sgm: true}
