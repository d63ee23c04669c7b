name: bad_custom_tag
datasets: !include datasets.yaml
stages:
  t: {kind: train, data: k:train, preset: kitti}
