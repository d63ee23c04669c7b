# A small base pipeline other test pipelines extend.
name: base
experiment: esnet-tests
seed: 1
model: {arch: esnet, width: 0.25, max_disp: 64}
runtime: {num_workers: 0, device: cpu}
datasets:
  sf: {kind: sceneflow, synthetic: {pairs: 8, seed: 1, size: [128, 64]}}
  k: {kind: kitti2015, synthetic: {pairs: 10, seed: 2, size: [128, 64]}}
stages:
  sf:
    kind: train
    data: sf
    preset: sceneflow
    iterations_per_round: 2
    crop: [64, 128]
    batch_size: 2
  k: {kind: finetune, from: sf, data: k:train, iterations_per_round: 2, crop: [64, 128], batch_size: 2}
  k_eval: {kind: evaluate, from: k, data: k:val}
