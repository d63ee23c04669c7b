name: bad_middlebury_synthetic
datasets:
  mb:
    kind: middlebury2014
    synthetic: {pairs: 8}
stages:
  ev: {kind: evaluate, data: mb}
