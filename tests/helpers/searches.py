"""The smoke search file the search tests run (a template: `.format(smoke=<pipelines/smoke folder>)`)."""

SMOKE_SEARCH = """\
name: t
metric: eval/epe
eta: 2
budgets: [0.5, 1.0]
candidates:
  - {smoke}/sf_k.yaml
  - {smoke}/sf_ds_k.yaml
  - {{pipeline: {smoke}/sf_k.yaml, name: sf_k_lr, set: ["stages.k.lr=1e-3"]}}
"""
