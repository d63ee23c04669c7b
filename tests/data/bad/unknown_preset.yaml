name: bad_unknown_preset
datasets:
  sf: {kind: sceneflow, synthetic: {pairs: 8}}
stages:
  t: {kind: train, data: sf:train, preset: scenflow}
