name: bad_cycle
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  a:
    kind: train
    from: b
    data: k:train
    preset: kitti
  b:
    kind: train
    from: a
    data: k:train
    preset: kitti
