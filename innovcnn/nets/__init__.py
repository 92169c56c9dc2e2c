"""Networks and what trains them alike: ResNet-18 backbone, PVNet, the Innovation CNN, the losses, precision,
run folders and checkpoints, the budget unit. May import innovcnn's root modules (errors, config, metrics, voting,
pnp, fields) and any datagen module, nothing above (tests/test_layers.py)."""
