# The LINEMOD protocol: the 13 LINEMOD objects from a BOP `lm/models` folder, a folder of background photos
# (SUN397, VOC or COCO work as they are), 10,000 rendered + 10,000 fused images per object, 640x480; trained on
# the generated images (optionally with BOP's `train_pbr` and real training images, see pvnet.train_sources),
# scored on the real BOP `lm` test split (the BOP19 targets, instances at least 10% visible). Folders, relative
# to this file (see pipelines/README.md):
#   ../data/lm/             BOP LINEMOD: models/, models_eval/, test/, test_targets_bop19.json (train_pbr/ optional)
#   ../data/lmo/            BOP Occlusion LINEMOD: models_eval/, test/, test_targets_bop19.json
#   ../data/backgrounds/SUN397/
# Then, on a GPU machine:
#   innovcnn run pipelines/linemod.yaml                           # generate, train PVNet + Innovation CNN, score lm
#   innovcnn evaluate pipelines/linemod.yaml --test-data ../data/lmo --targets ../data/lmo/test_targets_bop19.json \
#       --objects 1 5 6 8 9 10 11 12 --out ../out/linemod_runs/report_lmo --bop-results ../out/bop
# (datagen generate pipelines/linemod.yaml --workers 8 first where generation runs elsewhere; add
# --backend dask --scheduler HOST:8786 on a cluster.)
seed: 0
output: ../out/linemod
camera:
  width: 640
  height: 480
  K: [[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]]
objects:
  - {id: 1, name: ape, mesh: ../data/lm/models/obj_000001.ply, units: mm}
  - {id: 2, name: benchvise, mesh: ../data/lm/models/obj_000002.ply, units: mm}
  - {id: 4, name: camera, mesh: ../data/lm/models/obj_000004.ply, units: mm}
  - {id: 5, name: can, mesh: ../data/lm/models/obj_000005.ply, units: mm}
  - {id: 6, name: cat, mesh: ../data/lm/models/obj_000006.ply, units: mm}
  - {id: 8, name: driller, mesh: ../data/lm/models/obj_000008.ply, units: mm}
  - {id: 9, name: duck, mesh: ../data/lm/models/obj_000009.ply, units: mm}
  - id: 10
    name: eggbox
    mesh: ../data/lm/models/obj_000010.ply
    units: mm
    symmetries_discrete: [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]
  - id: 11
    name: glue
    mesh: ../data/lm/models/obj_000011.ply
    units: mm
    symmetries_discrete: [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]
  - {id: 12, name: holepuncher, mesh: ../data/lm/models/obj_000012.ply, units: mm}
  - {id: 13, name: iron, mesh: ../data/lm/models/obj_000013.ply, units: mm}
  - {id: 14, name: lamp, mesh: ../data/lm/models/obj_000014.ply, units: mm}
  - {id: 15, name: phone, mesh: ../data/lm/models/obj_000015.ply, units: mm}
keypoints: {num_fps: 8, include_center: true}
render:
  msaa: false          # platform: egl (default) or osmesa; or set DATAGEN_GL_PLATFORM
poses:
  sampler: sphere
  elevation_deg: [-30.0, 90.0]
  inplane_deg: [-180.0, 180.0]
  distance_mm: [500.0, 1200.0]
  center_window: [0.15, 0.15, 0.85, 0.85]
  min_visible_fraction: 0.7
backgrounds:
  source: ../data/backgrounds/SUN397
train_render: {count: 10000}
train_fuse: {count: 10000}
val: {count: 500}
test: {count: 1000}
generate:
  workers: 8
  backend: loky
  scene_size: 1000
  shard_size: 250
# Training at the paper's size on a GPU (bf16 autocast where the GPU has it, fp16 with a grad scaler otherwise;
# channels_last). PVNet follows clean-pvnet (Adam 1e-3 halved every 20 epochs, batch 32, 240 epochs), the
# Innovation CNN the paper (x0.85 every 10 epochs to 1e-5, batch 64, 50 epochs, T = 2, alpha 0.6, gamma 10).
# ImageNet weights: `imagenet` takes torchvision's resnet18-f37072fd.pth from torch's hub cache (downloaded
# there where the machine has the network); or give the file's path.
pvnet:
  epochs: 240
  batch_size: 32
  lr: 0.001
  lr_schedule: halve
  lr_step: 20
  height: 120
  width: 160
  net_width: 1.0
  num_workers: -1                  # the cores per rank less one
  precision: auto
  backbone_weights: imagenet
  val_every: 10
  val_images: 200
  zoom: {prob: 0.5, fill: 0.7, fill_jitter: [0.8, 1.2], shift: 0.1}
  # train_sources replace the generated train_render + train_fuse; uncomment to add BOP's PBR images and the
  # real training images of the LINEMOD papers (the image ids of each object's train.txt, in lm/test):
  # train_sources:
  #   - {split: train_render, weight: 1.0}
  #   - {split: train_fuse, weight: 1.0}
  #   - {root: ../data/lm, split: train_pbr, weight: 1.0}
  #   - {root: ../data/lm, split: test, weight: 0.5, image_lists: {1: ../data/lm_splits/ape/train.txt}}
innov:
  epochs: 50
  batch_size: 64
  lr: 0.001
  lr_schedule: paper
  lr_gamma: 0.85
  lr_step: 10
  lr_min: 0.00001
  height: 120
  width: 160
  net_width: 1.0
  num_workers: -1                  # the cores per rank less one
  precision: auto
  backbone_weights: imagenet
  val_every: 5
  val_images: 200
  zoom: {prob: 1.0, fill: 0.7, fill_jitter: [0.8, 1.2], shift: 0.1}
  T: 2
  alpha: 0.6
  gamma: 10.0
evaluate:
  data: {root: ../data/lm, split: test}          # delete to score the generated test split instead
  test_targets: ../data/lm/test_targets_bop19.json
  min_visib_fract: 0.1                            # as the BOP evaluation
  # image_lists: {1: ../data/lm_splits/ape/test.txt}   # the LINEMOD papers' test split, per object
  alpha: 0.01
  t_max: 120
  tol: 0.001
  record_every: 5
  overlays: 8
  batch_size: 32
  precision: auto
