name: bad_synthetic_pairs
datasets:
  k:
    kind: kitti2015
    synthetic:
      pairs: 0
stages:
  t: {kind: train, data: k:train, preset: kitti}
