extends: extends_self.yaml
name: bad_extends_self
stages:
  b: {kind: benchmark}
