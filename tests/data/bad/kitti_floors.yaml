name: bad_kitti_floors
datasets:
  k:
    kind: kitti2015
    synthetic: {pairs: 8, floors: 0.5}
stages:
  ev: {kind: evaluate, method: sgbm, data: "k:train"}
