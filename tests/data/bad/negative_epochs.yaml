name: bad_negative_epochs
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  pre:
    kind: pretrain
    data: k:train
    epochs: -5
