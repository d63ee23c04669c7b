name: bad_unknown_loss_key
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  pre:
    kind: pretrain
    data: k:train
    loss:
      alfa: 0.85
