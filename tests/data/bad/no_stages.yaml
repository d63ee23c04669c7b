name: bad_no_stages
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
