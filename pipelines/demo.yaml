# The embedded default: the project's three demo objects (assets/objects), procedural backgrounds, sized so
# that `innovcnn run pipelines/demo.yaml` (generate -> train PVNet -> train the Innovation CNN -> evaluate)
# finishes within 20 minutes on a 2-core CPU. The recipe of pipelines/accuracy.yaml at a quarter of its
# budget: one object trained (the other two occlude it in the test images and fill the fused training images),
# bf16 autocast + channels_last where the CPU has bf16 units, a cosine schedule ending at its floor, and the
# zoomed second pass on a crop around PVNet's own mask. The paper-sized run is pipelines/linemod.yaml on a GPU.
# Paths are relative to this file.
seed: 0
output: ../out/demo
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
train_render: {count: 2000}
train_fuse: {count: 2000}
val: {count: 100}
test: {count: 100}
generate: {workers: 2, scene_size: 200, shard_size: 50}
pvnet:
  max_steps: 2500
  batch_size: 16
  lr: 0.001
  lr_schedule: cosine
  lr_min: 0.00001
  warmup_steps: 100
  height: 96
  width: 128
  net_width: 0.5
  val_every: 0
  val_every_steps: 500
  val_images: 50
  num_workers: 0
  objects: [1]
  augment: {scale: [0.9, 1.1], rotation_deg: 10.0, min_visible: 0.9}
  zoom: {prob: 0.7, fill: 0.7, fill_jitter: [0.8, 1.2], shift: 0.1}
innov:
  max_steps: 400
  batch_size: 16
  lr: 0.001
  lr_schedule: cosine
  lr_min: 0.00001
  warmup_steps: 50
  height: 96
  width: 128
  net_width: 0.5
  val_every: 0
  num_workers: 0
  objects: [1]
  augment: {scale: [0.9, 1.1], rotation_deg: 10.0, min_visible: 0.9}
  zoom: {prob: 1.0, fill: 0.7, fill_jitter: [0.8, 1.2], shift: 0.1}
  T: 2
  alpha: 0.6
  gamma: 10.0
evaluate:
  objects: [1]
  alpha: 0.1
  t_max: 12
  record_every: 2
  overlays: 4
