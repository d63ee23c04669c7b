name: bad_crop_not_64
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  t:
    kind: train
    data: k:train
    preset: kitti
    crop: [300, 512]
