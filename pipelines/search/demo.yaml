# `orchestrate search pipelines/search/demo.yaml [--full]`: successive halving over six schedules of the demo world
# (quarter-width ESNet, pipelines/base/demo.yaml), ranked by D1-all on synthetic KITTI's validation pairs. Rung 0
# runs all six with every training stage cut to a quarter of its iterations, rung 1 the best three at a half (their
# first stage continued from its checkpoint, the stages after it trained again from their new upstream), rung 2 the
# best two whole; --full also runs all six whole, to check the winner and measure the compute saved
# (docs/benchmarks.md, "Schedule search").
name: demo
metric: eval/d1_all
mode: min
eta: 2
budgets: [0.25, 0.5, 1.0]
candidates:
  - demo/sf_k.yaml
  - demo/ds_k.yaml
  - demo/sf_ds_k.yaml
  - demo/ds_sf_k.yaml
  - demo/pre_sf_k.yaml
  - demo/pre_sf_ds_k.yaml
