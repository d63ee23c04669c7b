# The paper's best schedule on small synthetic worlds: SF*+SF+DS+K.
name: sf_ds_k
experiment: esnet-schedules
seed: 0
model: {arch: esnet, width: 1.0, max_disp: 192}
runtime: {num_workers: 2}
datasets:
  sf: {kind: sceneflow, synthetic: {pairs: 24, seed: 1}}
  ds: {kind: drivingstereo, synthetic: {pairs: 24, seed: 2}, resolution: half}
  k: {kind: kitti2015, synthetic: {pairs: 40, seed: 3, size: [320, 96]}}
stages:
  sf_pre: {kind: pretrain, data: sf:train, epochs: 30, crop: [384, 768], batch_size: 16}
  sf: {kind: train, from: sf_pre, data: sf:train, val: sf:test, preset: sceneflow}
  ds:
    kind: train
    from: sf
    data: ds:train
    val: ds:test
    preset: drivingstereo
    runtime: {num_workers: 4, log_every: 5}
  k: {kind: finetune, from: ds, data: k:train}
  k_eval: {kind: evaluate, from: k, data: k:val}
  bench: {kind: benchmark, from: k}
