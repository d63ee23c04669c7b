# A candidate of ../demo.yaml (orchestrate search): DS+K (the recipe of sf_k.yaml).
extends: ../../base/demo.yaml
name: search_ds_k
x-quick: &quick {preset: quick, amp: "off", bn_recalibrate: 25}
stages:
  ds: {<<: *quick, kind: train, data: "ds:train", val: "ds:test", iterations_per_round: 200}
  k: {<<: *quick, kind: finetune, from: ds, data: "k:train", iterations_per_round: 100, lr: 5.0e-4}
  k_val: {kind: evaluate, from: k, data: "k:val"}
