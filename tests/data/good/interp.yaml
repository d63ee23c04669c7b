# ${...} in block style: YAML forbids `{` in plain scalars inside flow {...} and [...].
name: ${PIPE_NAME:-interp}
experiment: "price $${NOT_A_VAR} in ${CURRENCY:-EUR}"
schedule: "${LABEL}"
datasets:
  k:
    kind: kitti2015
    synthetic:
      pairs: ${PAIRS:-20}
      seed: ${KSEED}
  sf:
    kind: sceneflow
    root: "${SF_ROOT}/sceneflow"
    pass: cleanpass
stages:
  t:
    kind: train
    data: k:train
    preset: kitti
    lr: ${LR:-1e-5}
    val_pairs: "${VAL_PAIRS:-3}"
  pre:
    kind: pretrain
    data: sf:train
    jitter: ${JITTER:-0.2}
    amp: ${AMP:-off}
