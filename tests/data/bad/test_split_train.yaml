name: bad_test_split_train
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8, test_pairs: 4}}
stages:
  t:
    kind: finetune
    data: k:test
