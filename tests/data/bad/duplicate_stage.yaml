name: bad_duplicate_stage
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  pre: {kind: pretrain, data: k:train}
  t: {kind: train, from: pre, data: k:train, preset: kitti}
  pre: {kind: pretrain, data: k:all}
