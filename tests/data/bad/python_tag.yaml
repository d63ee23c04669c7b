name: bad_python_tag
datasets:
  k: {kind: kitti2015, synthetic: {pairs: 8}}
stages:
  t:
    kind: train
    data: k:train
    preset: !!python/object/apply:os.system ["echo pwned > /tmp/esnet_pwned"]
