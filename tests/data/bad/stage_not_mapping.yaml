name: bad_stage_not_mapping
stages:
  b: benchmark
