name: bad_split
datasets:
  sf: {kind: sceneflow, synthetic: {pairs: 8}}
stages:
  t:
    kind: train
    data: sf:val
    preset: sceneflow
