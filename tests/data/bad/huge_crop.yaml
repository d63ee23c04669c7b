name: bad_huge_crop
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  t:
    kind: train
    data: k:train
    preset: kitti
    crop: [1000000000000, 512]
