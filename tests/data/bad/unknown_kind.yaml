name: bad_unknown_kind
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  t:
    kind: trian
    data: k:train
