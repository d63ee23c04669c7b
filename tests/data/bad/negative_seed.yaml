name: bad_negative_seed
seed: -1
stages:
  b: {kind: benchmark}
