name: bad_wrong_type
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  t:
    kind: train
    data: k:train
    preset: kitti
    batch_size: lots
