name: bad_from_evaluate
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  t: {kind: train, data: k:train, preset: kitti}
  ev: {kind: evaluate, from: t, data: k:val}
  again:
    kind: finetune
    from: ev
    data: k:train
