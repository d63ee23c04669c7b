# The demo's synthetic world and a quarter-width ESNet: all four schedules (and SGBM) ran in 12 minutes on 2 cores of
# an AMX Xeon (bf16, session 5), and run in 18 on 2 cores of an AVX2-only EPYC (fp32: `amp: auto`, session 7).
# The worlds are generated into the workspace on first use (runs/data/<identity>).
experiment: demo-schedules
seed: 0
model: {arch: esnet, width: 0.25}
runtime: {num_workers: 0, log_every: 25, checkpoint_every: 200}
datasets:
  sf: {kind: sceneflow, synthetic: {pairs: 300, seed: 11, size: [384, 192], test_pairs: 6}}
  ds: {kind: drivingstereo, synthetic: {pairs: 300, seed: 12, size: [384, 192], test_pairs: 6}}
  k: {kind: kitti2015, synthetic: {pairs: 60, seed: 13, size: [448, 192], test_pairs: 4}}
