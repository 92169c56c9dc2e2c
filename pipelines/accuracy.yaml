# The CPU accuracy check of bench/accuracy.py: PVNet against PVNet + Innovation CNN on the `test` split, at a
# size that trains in about 25 minutes on 2 cores. Easier than the demo so that PVNet learns something in that
# budget: objects nearer the camera, an elevation band, milder augmentation, one object trained (the other two
# are in every test image as occluders and in the fused training images). Paths are relative to this file.
seed: 1
output: ../out/accuracy
camera:
  width: 640
  height: 480
  K: [[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]]
objects:
  - {id: 1, name: gourd, mesh: ../assets/objects/demo_01_gourd.obj, units: mm}
  - {id: 2, name: horn, mesh: ../assets/objects/demo_02_horn.obj, units: mm}
  - {id: 3, name: tuber, mesh: ../assets/objects/demo_03_tuber.obj, units: mm}
keypoints: {num_fps: 8, include_center: true}
render: {msaa: false}
poses:
  sampler: sphere
  elevation_deg: [0.0, 60.0]
  distance_mm: [300.0, 420.0]
  min_visible_fraction: 0.9
backgrounds: {source: procedural}
train_render: {count: 800}
train_fuse: {count: 800}
test: {count: 300}
generate: {workers: 2, scene_size: 200, shard_size: 50}
pvnet:
  epochs: 100
  max_steps: 5000
  batch_size: 16
  lr: 0.001
  height: 72
  width: 96
  net_width: 0.5
  val_every: 0
  num_workers: 0
  objects: [1]
  augment: {scale: [0.9, 1.1], rotation_deg: 10.0, min_visible: 0.9}
innov:
  epochs: 100
  max_steps: 1000
  batch_size: 16
  lr: 0.001
  height: 72
  width: 96
  net_width: 0.5
  val_every: 0
  num_workers: 0
  objects: [1]
  augment: {scale: [0.9, 1.1], rotation_deg: 10.0, min_visible: 0.9}
  T: 2
  alpha: 0.6
  gamma: 10.0
evaluate:
  objects: [1]
  alpha: 0.1
  t_max: 12
  record_every: 2
  overlays: 4
