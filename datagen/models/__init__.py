"""Meshes in mm, BOP model files (models_info.json, PLY) and the embedded demo objects. May import config,
bop and datagen's root modules (tests/test_layers.py)."""
