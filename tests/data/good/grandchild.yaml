extends: child.yaml
name: grandchild
seed: 7
stages:
  bench: {repeats: 2}
