name: bad_pass_on_kitti
datasets:
  k:
    kind: kitti2015
    synthetic: {pairs: 8}
    pass: cleanpass
stages:
  t: {kind: train, data: k:train, preset: kitti}
