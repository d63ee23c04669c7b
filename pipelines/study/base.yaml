# The study's world (docs/results.md): quarter-width models on synthetic Scene Flow, DrivingStereo and KITTI,
# run with `--seed 0 --seed 1 --seed 2`. The seed moves initialisation and data order; the worlds stay fixed.
# Every training stage uses the product's small-budget recipe (`preset: quick`, the time-to-accuracy recipe of
# docs/benchmarks.md) at 500 iterations per dataset and 1200 at the preset's own lr for the KITTI fine-tune (each
# length was underfit: session 15's 200 -> 600 took ESNet SF+DS+K 20.5 -> 14.6 % D1-all on seed 0, session 21's
# 600 -> 1200 took it 14.0 -> 11.8 %, ESNet-M 23.3 -> 16.7 %). Since session 25 a `finetune` stage's quick preset
# trains on batch 4 of 128x256 crops, not 8 of 64x256 (ESNet-M SF+DS+K 20.5 -> 17.0 %, three seeds; docs/results.md
# "Session 25"); every stage of the same data and upstream has one
# config everywhere, so schedules share prefixes (and Table II's rows are Table III's stages).
experiment: study
seed: 0
model: {arch: esnet, width: 0.25}
runtime: {num_workers: 0, threads: 2, log_every: 25, checkpoint_every: 250}
datasets:
  # floors: the time-to-accuracy world's ground planes in half the flying training scenes (docs/benchmarks.md).
  sf: {kind: sceneflow, synthetic: {pairs: 1000, seed: 21, size: [384, 192], test_pairs: 16, floors: 0.5}}
  ds: {kind: drivingstereo, synthetic: {pairs: 1000, seed: 22, size: [384, 192], test_pairs: 16}}
  # 200 pairs, so the authors' 20-image validation split exists; 180 remain for fine-tuning.
  k: {kind: kitti2015, synthetic: {pairs: 200, seed: 23, size: [448, 192]}}
