name: bad_malformed_variable
datasets:
  sf:
    kind: sceneflow
    root: ${SCENEFLOW ROOT}
stages:
  t: {kind: train, data: sf:train, preset: sceneflow}
