name: bad_latin1
experiment: café
stages:
  b: {kind: benchmark}
