name: bad_duplicate_key
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  pre:
    kind: pretrain
    data: k:train
    epochs: 3
    epochs: 30
