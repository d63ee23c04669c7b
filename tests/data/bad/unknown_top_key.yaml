name: bad_unknown_top_key
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stage:
  t: {kind: train, data: k:train, preset: kitti}
