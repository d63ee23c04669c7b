name: bad_recursive_alias
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
loop: &loop [1, *loop]
stages:
  t: {kind: train, data: k:train, preset: kitti}
