name: bad_unknown_arch
model:
  arch: esnett
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  t: {kind: train, data: k:train, preset: kitti}
