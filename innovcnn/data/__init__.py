"""Training samples: sources mixed by weight, image lists, augmentation, the dataset of one object. May import
nets, innovcnn's root modules (errors, config, metrics, voting, pnp, fields) and any datagen module, nothing above
(tests/test_layers.py)."""
