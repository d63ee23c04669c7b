name: bad_weights_length
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  t:
    kind: train
    data: k:train
    rounds:
      - {weights: [1, 1, 1, 1, 1, 1, 1], epochs: 2}
      - {weights: [1, 0.5, 0.25], epochs: 2}
