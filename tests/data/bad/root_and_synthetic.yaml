name: bad_root_and_synthetic
datasets:
  k:
    kind: kitti2015
    root: /data/kitti
    synthetic: {pairs: 8}
stages:
  t: {kind: train, data: k:train, preset: kitti}
