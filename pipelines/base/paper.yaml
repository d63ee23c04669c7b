# Dataset roots come from SCENEFLOW_ROOT, DRIVINGSTEREO_ROOT and KITTI2015_ROOT (defaults under ./data).
# Shared by the paper-scale ESNet schedules: the real datasets (roots from the environment), the model and the
# paper's training set-up (DESIGN section 5: batch 16, crops 384x768 SF / 256x768 DS / 256x512 KITTI).
experiment: esnet-schedules
seed: 0
model: {arch: esnet, width: 1.0, max_disp: 192}
runtime: {num_workers: 4, log_every: 50, checkpoint_every: 1000}
datasets:
  sf: {kind: sceneflow, root: "${SCENEFLOW_ROOT:-data/SceneFlow}", pass: finalpass}
  ds: {kind: drivingstereo, root: "${DRIVINGSTEREO_ROOT:-data/DrivingStereo}", resolution: half}
  k: {kind: kitti2015, root: "${KITTI2015_ROOT:-data/KITTI2015}"}
