name: bad_unknown_upstream
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  sf: {kind: pretrain, data: k:train}
  k:
    kind: finetune
    from: sff
    data: k:train
