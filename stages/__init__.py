"""Stage kinds (pretrain, train, finetune, evaluate, benchmark) behind one small contract (stages.base)."""
