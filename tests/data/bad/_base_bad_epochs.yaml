# A base file with an error: loading a child must point here.
name: base_bad_epochs
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  pre:
    kind: pretrain
    data: k:train
    epochs: -1
