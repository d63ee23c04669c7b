# `orchestrate search pipelines/search/demo.yaml [--full]`: successive halving over six schedules of the demo world
# (quarter-width ESNet, pipelines/base/demo.yaml), ranked by D1-all on synthetic KITTI's validation pairs. Rung 0
# runs all six with every training stage cut to a quarter of its iterations; rung 1 runs the best two whole (their
# first stage continued from its checkpoint, the stages after it trained again from their new upstream). --full
# also runs all six whole, to check the winner and measure the compute saved (docs/benchmarks.md, "Schedule
# search": with eta 2 over [0.25, 0.5, 1.0] the same winner came out, for 8 % more compute than all six whole).
name: demo
metric: eval/d1_all
mode: min
eta: 3
budgets: [0.25, 1.0]
candidates:
  - demo/sf_k.yaml
  - demo/ds_k.yaml
  - demo/sf_ds_k.yaml
  - demo/ds_sf_k.yaml
  - demo/pre_sf_k.yaml
  - demo/pre_sf_ds_k.yaml
