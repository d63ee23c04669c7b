# A candidate of ../demo.yaml (orchestrate search): SF*+SF+K, unsupervised pre-training on Scene Flow first.
extends: ../../base/demo.yaml
name: search_pre_sf_k
x-quick: &quick {preset: quick, amp: "off", bn_recalibrate: 25}
stages:
  sf_pre: {kind: pretrain, data: "sf:train", val: "sf:test", iterations: 60, batch_size: 4, crop: [128, 256]}
  sf: {<<: *quick, kind: train, from: sf_pre, data: "sf:train", val: "sf:test", iterations_per_round: 200}
  k: {<<: *quick, kind: finetune, from: sf, data: "k:train", iterations_per_round: 100, lr: 5.0e-4}
  k_val: {kind: evaluate, from: k, data: "k:val"}
