name: bad_extends_missing
extends: no_such_base.yaml
stages:
  b: {kind: benchmark}
