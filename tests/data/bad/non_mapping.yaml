# a list is not a pipeline
- name: bad_non_mapping
- stages: {}
