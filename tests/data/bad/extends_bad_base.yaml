extends: _base_bad_epochs.yaml
name: bad_extends_bad_base
stages:
  ev: {kind: evaluate, from: pre, data: k:val}
