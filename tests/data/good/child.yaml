extends: base.yaml
name: child
model: {width: 0.5}
runtime: {num_workers: 1}
stages:
  k:
    batch_size: 4
    runtime: {log_every: 1}
  k_eval: null
  bench: {kind: benchmark, from: k, repeats: 1}
