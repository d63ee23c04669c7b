name: bad_unknown_dataset_kind
datasets:
  k:
    kind: kitti2012
    root: /data/kitti
stages:
  t: {kind: train, data: k:train, preset: kitti}
