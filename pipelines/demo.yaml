# The embedded default: the project's three demo objects (assets/objects), procedural backgrounds, sized so
# that `innovcnn run pipelines/demo.yaml` (generate -> train PVNet -> train the Innovation CNN -> evaluate)
# finishes within 2,200 budget units (20 minutes where the unit takes 550 ms; bench/train_step.py measures it)
# on a 2-core CPU with no GPU and no pretrained weights. The problem is chosen so that this budget learns it:
# object 1 seen from a third of the turn (azimuth -60..60 deg), an elevation band of 20..40 deg, in-plane
# angles within +-10 deg and distances within +-5% of 360 mm, the object large in the zoomed crop; the other
# two objects fill the fused training images and occlude it in `val` and `test`, which are drawn from the same
# ranges. LINEMOD asks for every view at 0.5-1.1 m, which takes the GPU recipe of pipelines/linemod.yaml;
# pipelines/accuracy.yaml is the harder CPU problem. The PVNet recipe was chosen on `val` (README, "The demo").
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
  elevation_deg: [20.0, 40.0]
  azimuth_deg: [-60.0, 60.0]
  inplane_deg: [-10.0, 10.0]
  distance_mm: [342.0, 378.0]
  min_visible_fraction: 0.9
backgrounds: {source: procedural}
train_render: {count: 1500}
train_fuse: {count: 1500}
val: {count: 100}
test: {count: 100}
generate: {workers: 2, scene_size: 200, shard_size: 50}
pvnet:
  max_steps: 1100
  batch_size: 16
  lr: 0.001
  lr_schedule: cosine
  lr_min: 0.00001
  warmup_steps: 100
  loss_norm: batch
  loss_beta: 0.0
  height: 96
  width: 128
  net_width: 0.5
  val_every: 0
  val_every_steps: 550
  val_images: 50
  num_workers: 0
  num_threads: 0
  prefetch: 1
  objects: [1]
  augment: {scale: [0.9, 1.1], rotation_deg: 10.0, min_visible: 0.9}
  zoom: {prob: 0.7, fill: 0.7, fill_jitter: [0.8, 1.2], shift: 0.1}
innov:
  max_steps: 370        # batch 8 (a step 0.54x the time of one of 16): the time of 200 steps of 16, 1.85x the updates
  batch_size: 8
  lr: 0.001
  lr_schedule: cosine
  loss_beta: 0.0
  lr_min: 0.00001
  warmup_steps: 40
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
  pnp: iterative       # chosen on val: PVNet ADD(-S) 66% / AUC 0.802 against 49% / 0.735 for pnp: uncertainty
  alpha: 0.2           # on val (this demo's models): 0.05 / 0.1 / 0.2 / 0.3 give PVNet + Innovation 59 / 59 / 63 / 57%, AUC 0.781 / 0.786 / 0.788 / 0.782 (PVNet 59%, 0.771)
  t_max: 12
  record_every: 2
  overlays: 4
