name: bad_extends_cycle_a
extends: extends_cycle_b.yaml
