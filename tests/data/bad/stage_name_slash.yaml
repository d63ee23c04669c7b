name: bad_stage_name_slash
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  pre: {kind: pretrain, data: k:train}
  a/b: {kind: train, from: pre, data: k:train, preset: kitti}
