name: bad_extends_cycle_b
extends: extends_cycle_a.yaml
stages:
  b: {kind: benchmark}
