# The CPU accuracy check of bench/accuracy.py: PVNet against PVNet + Innovation CNN on the occluded `test`
# split, sized for a 2-core CPU. One object trained (the other two are in every test image as occluders and
# in the fused training images); objects nearer the camera than LINEMOD, an elevation band, every azimuth and
# in-plane angle: the harder problem next to pipelines/demo.yaml. The budget: at most 13,000 budget units of
# PVNet training (120 minutes where the unit takes 550 ms; innovcnn.nets.budget), on both cores (num_threads 0,
# the loader's prefetch thread). The recipe is the demo's learning-efficiency study's choice on `val` (the L1
# field loss, loss_beta 0, against smooth-L1; README, "The demo"), with clean-pvnet's loss normalisation over
# the batch (loss_norm: batch, chosen on this problem's `val` in session 4: final val AUC 0.303 against 0.271),
# bf16 autocast and channels_last where the CPU has bf16 units (fp32 + channels_last elsewhere), a cosine
# schedule that reaches its floor at max_steps and the zoomed second pass (70% of the training samples are
# crops around the object's box; at test time PVNet runs again on such a crop around its own first-pass mask),
# and physics scenes (train_physics: the three objects dropped on a textured plane among distractors, 120 scenes
# of 25 views) mixed into both trainings as a third source of equal weight (chosen on `val` against the two
# splits alone: final val AUC 0.529 against 0.513; README, "Physics scenes").
# Settings are chosen on `val`; `test` is only reported. Paths are relative to this file.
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
train_render: {count: 6000}
train_fuse: {count: 6000}
train_physics:           # physics scenes mixed into training (README, "Physics scenes"): chosen on val, AUC 0.529 against 0.513
  count: 3000
  views: 25
  area_mm: 180.0
  camera: {distance_mm: [450.0, 650.0], elevation_deg: [20.0, 60.0], lookat_jitter_mm: 20.0}
val: {count: 200}
test: {count: 300}
generate: {workers: 2, scene_size: 200, shard_size: 50}
pvnet:
  loss_norm: batch
  loss_beta: 0.0
  max_steps: 11000       # ~1.17 units a step with loading and val excluded: within 13,000 units
  batch_size: 16
  lr: 0.001
  lr_schedule: cosine
  lr_min: 0.00001
  warmup_steps: 200
  height: 96
  width: 128
  net_width: 0.5
  val_every: 0
  val_every_steps: 1100   # ten points on the val curve
  val_images: 100
  num_workers: 0
  num_threads: 0
  prefetch: 1
  objects: [1]
  augment: {scale: [0.9, 1.1], rotation_deg: 10.0, min_visible: 0.9}
  zoom: {prob: 0.7, fill: 0.7, fill_jitter: [0.8, 1.2], shift: 0.1}
  train_sources:          # the three training splits, one weight each
    - {split: train_render, weight: 1.0}
    - {split: train_fuse, weight: 1.0}
    - {split: train_physics, weight: 1.0}
innov:
  max_steps: 1000       # chosen on val against 300: PVNet + Innovation val AUC 0.618 against 0.589 (each at its best alpha)
  batch_size: 16
  lr: 0.001
  lr_schedule: cosine
  loss_beta: 0.0
  lr_min: 0.00001
  warmup_steps: 100
  height: 96
  width: 128
  net_width: 0.5
  val_every: 0
  val_every_steps: 100
  val_images: 64
  num_workers: 0
  objects: [1]
  augment: {scale: [0.9, 1.1], rotation_deg: 10.0, min_visible: 0.9}
  zoom: {prob: 1.0, fill: 0.7, fill_jitter: [0.8, 1.2], shift: 0.1}
  train_sources:          # the same as PVNet's
    - {split: train_render, weight: 1.0}
    - {split: train_fuse, weight: 1.0}
    - {split: train_physics, weight: 1.0}
  T: 2
  alpha: 0.6
  gamma: 10.0
evaluate:
  objects: [1]
  pnp: iterative       # bench/accuracy.py chooses the solver and alpha on val (--pnps, --alphas)
  alpha: 0.05
  t_max: 12
  record_every: 2
  overlays: 4
