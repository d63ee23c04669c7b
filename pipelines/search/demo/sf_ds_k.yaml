# A candidate of ../demo.yaml (orchestrate search): SF+DS+K; its `sf` stage is sf_k.yaml's.
extends: ../../base/demo.yaml
name: search_sf_ds_k
x-quick: &quick {preset: quick, amp: "off", bn_recalibrate: 25}
stages:
  sf: {<<: *quick, kind: train, data: "sf:train", val: "sf:test", iterations_per_round: 200}
  ds: {<<: *quick, kind: train, from: sf, data: "ds:train", val: "ds:test", iterations_per_round: 200}
  k: {<<: *quick, kind: finetune, from: ds, data: "k:train", iterations_per_round: 100, lr: 5.0e-4}
  k_val: {kind: evaluate, from: k, data: "k:val"}
