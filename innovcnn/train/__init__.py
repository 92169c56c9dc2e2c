"""Training: epoch batches and DDP shares, the PVNet and Innovation steps, the loop's hooks, the one training
loop. May import eval and the layers below it and datagen; pipeline, predict and cli are above (tests/test_layers.py)."""
