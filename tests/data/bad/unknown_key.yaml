name: bad_unknown_key
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  sf:
    kind: train
    data: k:train
    preset: kitti
    bach_size: 8
