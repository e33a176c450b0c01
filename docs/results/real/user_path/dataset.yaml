format_version: 1
name: shenandoah_farm
description: ''
maps:
  map:
    path: ../shenandoah_heldout/map.tif
    description: ''
recordings:
- name: route_00
  path: ../shenandoah_heldout/bags/route_00
  map: map
  split: train
  source: default
- name: route_01
  path: ../shenandoah_heldout/bags/route_01
  map: map
  split: train
  source: default
- name: route_02
  path: ../shenandoah_heldout/bags/route_02
  map: map
  split: train
  source: default
- name: route_03
  path: ../shenandoah_heldout/bags/route_03
  map: map
  split: train
  source: default
- name: route_04
  path: ../shenandoah_heldout/bags/route_04
  map: map
  split: seen_test
  source: default
- name: route_05
  path: ../shenandoah_heldout/bags/route_05
  map: map
  split: unseen_test
  source: default
provenance: null
