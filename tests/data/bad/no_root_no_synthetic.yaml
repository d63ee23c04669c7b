name: bad_no_root_no_synthetic
datasets:
  k: {kind: kitti2015}
stages:
  t: {kind: train, data: k:train, preset: kitti}
