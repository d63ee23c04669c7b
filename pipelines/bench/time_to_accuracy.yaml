# Time to accuracy: the product's small-budget recipe (`preset: quick`) for the best quarter-width ESNet this
# 2-core CPU trains in about 10 minutes, on a fresh synthetic Scene Flow world, scored on 16 unseen test pairs.
# 2500 iterations take 9 minutes of training on a 2-core AVX2 EPYC in fp32, decoded samples kept in memory
# (session 8; 2000 filled the 10 minutes before); a 2-core AMX Xeon in bf16 trained 4000 in 10 minutes from disk
# (`--set stages.sf.iterations_per_round=4000`, sessions 5-6).
# `benchmarks/time_to_accuracy.py` runs it for ESNet and ESNet-M and writes the learning curve to
# docs/benchmarks.md; `--set model.arch=esnet_m` runs the ESNet-M twin by hand.
name: time_to_accuracy
experiment: time-to-accuracy
seed: 0
model: {arch: esnet, width: 0.25}
# val_every draws the learning curve (validation changes no weight; never part of a key).
runtime: {num_workers: 0, threads: 2, log_every: 50, checkpoint_every: 500, val_every: 500}
datasets:
  # floors: half the flying training scenes get a ground plane (session 14: the same Scene Flow test, stand-ins of
  # other cameras -4 to -7 points of bad-2 over two seeds); the 16 test pairs are those of the world without.
  sf: {kind: sceneflow, synthetic: {pairs: 1000, seed: 21, size: [384, 192], test_pairs: 16, floors: 0.5}}
stages:
  sf: {kind: train, data: "sf:train", val: "sf:test", preset: quick, iterations_per_round: 2500}
  sf_test: {kind: evaluate, from: sf, data: "sf:test", visualize: 4}
  # The same predictions refined as `orchestrate predict` does by default (esnet.refine): each pixel matched within
  # 8 px of the prediction, then the left-view-guided weighted median sharpens the outlines, both twice over
  # (docs/benchmarks.md "Session 17", "Session 18"); `sf_test` stays the network's own figure.
  sf_test_refined: {kind: evaluate, from: sf, data: "sf:test", visualize: 4, refine: 7, match: 8, passes: 2}
  # As `orchestrate predict` answers by default since session 19: semi-global matching of the views around the
  # network's map (esnet.sgm), then the median of radius 7 (docs/benchmarks.md "Session 19").
  sf_test_sgm: {kind: evaluate, from: sf, data: "sf:test", visualize: 4, refine: 7, sgm: true}
