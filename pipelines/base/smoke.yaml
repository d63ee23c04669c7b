# Tiny synthetic worlds and a 1/16-width ESNet: each smoke schedule runs in well under a minute (tests use them).
experiment: smoke
seed: 0
model: {arch: esnet, width: 0.0625}
runtime: {num_workers: 0, log_every: 2, checkpoint_every: 4, progress: false}
datasets:
  sf: {kind: sceneflow, synthetic: {pairs: 8, seed: 1, size: [256, 128], test_pairs: 2}}
  ds: {kind: drivingstereo, synthetic: {pairs: 8, seed: 2, size: [256, 128], test_pairs: 2}}
  k: {kind: kitti2015, synthetic: {pairs: 8, seed: 3, size: [320, 128], test_pairs: 2}}
