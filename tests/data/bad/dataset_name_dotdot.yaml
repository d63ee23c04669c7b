name: bad_dataset_name
datasets:
  ..: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  t: {kind: benchmark}
