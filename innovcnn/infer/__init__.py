"""The inference chain: the first and zoomed pass, voting + PnP, refinement (Algorithm 1). May import data,
nets, innovcnn's root modules and datagen, not eval, train or above (tests/test_layers.py)."""
