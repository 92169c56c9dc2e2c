"""What is in front of the camera: pose sampling, backgrounds, rigid bodies at rest (physics). May import
models, config, bop and datagen's root modules (tests/test_layers.py)."""
