name: bad_unset_variable
datasets:
  sf:
    kind: sceneflow
    root: ${ESNET_TEST_SURELY_UNSET_ROOT}/sceneflow
stages:
  t: {kind: train, data: sf:train, preset: sceneflow}
