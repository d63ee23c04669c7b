# A candidate of ../demo.yaml (orchestrate search): the demo world's SF+K. `preset: quick` at 200 / 100 iterations,
# without bf16 (this CPU has no bf16 instructions: autocast ran 6x slower than fp32) and with a shorter precise BN.
extends: ../../base/demo.yaml
name: search_sf_k
x-quick: &quick {preset: quick, amp: "off", bn_recalibrate: 25}
stages:
  sf: {<<: *quick, kind: train, data: "sf:train", val: "sf:test", iterations_per_round: 200}
  k: {<<: *quick, kind: finetune, from: sf, data: "k:train", iterations_per_round: 100, lr: 5.0e-4}
  k_val: {kind: evaluate, from: k, data: "k:val"}
