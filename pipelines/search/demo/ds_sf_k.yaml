# A candidate of ../demo.yaml (orchestrate search): DS+SF+K; its `ds` stage is ds_k.yaml's.
extends: ../../base/demo.yaml
name: search_ds_sf_k
x-quick: &quick {preset: quick, amp: "off", bn_recalibrate: 25}
stages:
  ds: {<<: *quick, kind: train, data: "ds:train", val: "ds:test", iterations_per_round: 200}
  sf: {<<: *quick, kind: train, from: ds, data: "sf:train", val: "sf:test", iterations_per_round: 200}
  k: {<<: *quick, kind: finetune, from: sf, data: "k:train", iterations_per_round: 100, lr: 5.0e-4}
  k_val: {kind: evaluate, from: k, data: "k:val"}
