# The same first three computations as prefix_a.yaml, spelt differently, then another continuation.
name: other_schedule
experiment: schedules-b
seed: 5
model: {arch: esnet_m, width: 0.25, max_disp: 64}
runtime: {num_workers: 6, log_every: 1, checkpoint_every: 3, progress: false}
datasets:
  scene: {kind: sceneflow, pass: finalpass, synthetic: {pairs: 8, seed: 1}}
  driving: {kind: drivingstereo, resolution: half, synthetic: {pairs: 8, seed: 2}}
  kitti: {kind: kitti2015, synthetic: {pairs: 10, seed: 3}}
stages:
  unsupervised: {kind: pretrain, data: scene:train, iterations: 4, crop: [64, 128], batch_size: 2, epochs: null}
  supervised:
    kind: train
    from: unsupervised
    data: scene:train
    val: scene:test
    preset: sceneflow
    iterations_per_round: 2
    crop: [64, 128]
    batch_size: 2
    runtime: {num_workers: 1}
  driving_stage: {kind: train, from: supervised, data: driving, preset: drivingstereo, iterations_per_round: 2,
                  crop: [64, 128], batch_size: 2}
  kitti_stage: {kind: finetune, from: driving_stage, data: kitti:train, iterations_per_round: 3, crop: [64, 128],
                batch_size: 2}
