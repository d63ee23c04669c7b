# no name
stages:
  b: {kind: benchmark}
