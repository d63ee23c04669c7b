# The study's world (docs/results.md): quarter-width models on synthetic Scene Flow, DrivingStereo and KITTI,
# run with `--seed 0 --seed 1 --seed 2`. The seed moves initialisation and data order; the worlds stay fixed.
# Every training stage of the same data and upstream has one config everywhere, so schedules share prefixes.
# Learning rates are 5x the paper's (5e-4 for pretrain/train, 1e-4 for the KITTI fine-tune): with 100 iterations
# instead of hundreds of epochs, the paper's 1e-4 leaves a quarter-width ESNet at EPE 11.8 px on DS where 5e-4 and
# 1e-3 reach 6.0 px (2e-3 diverges); see docs/results.md.
experiment: study
seed: 0
model: {arch: esnet, width: 0.25}
runtime: {num_workers: 1, log_every: 10, checkpoint_every: 50}
datasets:
  sf: {kind: sceneflow, synthetic: {pairs: 64, seed: 21, size: [384, 192], test_pairs: 16}}
  ds: {kind: drivingstereo, synthetic: {pairs: 64, seed: 22, size: [384, 192], test_pairs: 16}}
  # 200 pairs, so the authors' 20-image validation split exists; 180 remain for fine-tuning.
  k: {kind: kitti2015, synthetic: {pairs: 200, seed: 23, size: [448, 192]}}
