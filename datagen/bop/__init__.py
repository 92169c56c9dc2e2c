"""The BOP dataset on disk: the format (file names, readers, the scene JSON), atomic writes, the PNG encoder,
one frame's files, finished-scene checks, what a dataset folder holds, run ownership. May import datagen's root
modules (errors, geometry, frame, targets, keypoints), nothing above (tests/test_layers.py)."""
