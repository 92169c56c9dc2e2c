# The embedded default: the project's three demo objects (assets/objects), procedural backgrounds, sized so
# that `innovcnn run pipelines/demo.yaml` (generate -> train PVNet -> train the Innovation CNN -> evaluate)
# finishes within 20 minutes on a 2-core CPU. Accuracy at this size is low; the paper-sized run is
# pipelines/linemod.yaml on a GPU. Paths are relative to this file.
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
  elevation_deg: [-30.0, 90.0]
  distance_mm: [350.0, 650.0]       # closer than LINEMOD, so that objects cover pixels at 64x80
  min_visible_fraction: 0.8
backgrounds: {source: procedural}
train_render: {count: 600}
train_fuse: {count: 600}
test: {count: 60}
generate: {workers: 2, scene_size: 200, shard_size: 50}
# training at 64x80 with half-width nets (a CPU budget); the paper: 120x160, full width, batch 64, 50 epochs
pvnet:
  epochs: 100
  max_steps: 800
  batch_size: 16
  lr: 0.001
  height: 64
  width: 80
  net_width: 0.5
  val_every: 0
  num_workers: 0
  objects: [1, 2]
innov:
  epochs: 100
  max_steps: 300
  batch_size: 16
  lr: 0.001
  height: 64
  width: 80
  net_width: 0.5
  val_every: 0
  num_workers: 0
  objects: [1, 2]
  T: 2
  alpha: 0.6
  gamma: 10.0
evaluate:
  objects: [1, 2]
  alpha: 0.1
  t_max: 12
  record_every: 2
  overlays: 4
