# SF*+SF+DS+K; shares its first three stages with prefix_b.yaml under other names.
name: sf_ds_k_small
experiment: schedules-a
seed: 5
model: {arch: esnet_m, width: 0.25, max_disp: 64}
runtime: {num_workers: 2}
datasets:
  sf: {kind: sceneflow, synthetic: {pairs: 8, seed: 1}}
  ds: {kind: drivingstereo, synthetic: {pairs: 8, seed: 2}}
  k: {kind: kitti2015, synthetic: {pairs: 10, seed: 3}}
stages:
  sf_pre: {kind: pretrain, data: sf, iterations: 4, crop: [64, 128], batch_size: 2}
  sf: {kind: train, from: sf_pre, data: sf:train, val: sf:test, preset: sceneflow, iterations_per_round: 2,
       crop: [64, 128], batch_size: 2}
  ds: {kind: train, from: sf, data: ds:train, preset: drivingstereo, iterations_per_round: 2, crop: [64, 128],
       batch_size: 2}
  k: {kind: finetune, from: ds, data: k:train, iterations_per_round: 2, crop: [64, 128], batch_size: 2}
  k_eval: {kind: evaluate, from: k, data: k:val}
