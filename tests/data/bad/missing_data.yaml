name: bad_missing_data
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  t:
    kind: train
    preset: kitti
