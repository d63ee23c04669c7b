name: bad_preset_and_rounds
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  t:
    kind: train
    data: k:train
    preset: kitti
    rounds: [{weights: [1, 0, 0, 0, 0, 0, 0], epochs: 1}]
