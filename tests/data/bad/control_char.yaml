name: bad_control
experiment: ab
stages:
  b: {kind: benchmark}
