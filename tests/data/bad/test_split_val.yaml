name: bad_test_split_val
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8, test_pairs: 4}}
stages:
  pre:
    kind: pretrain
    data: k:all
    val: k:test
