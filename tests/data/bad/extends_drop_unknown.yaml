extends: ../good/base.yaml
name: bad_extends_drop_unknown
stages:
  k_evall: null
