name: bad_runtime_unknown_key
runtime:
  num_worker: 2
stages:
  b: {kind: benchmark}
