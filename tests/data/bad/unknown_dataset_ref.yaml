name: bad_unknown_dataset_ref
datasets:
  kitti: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  t:
    kind: train
    data: kiti:train
    preset: kitti
