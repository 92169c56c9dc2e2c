"""The pipeline file: typed dataclasses, every value check at load, the split registry. May import bop and
datagen's root modules, nothing above: the split registry names its frame makers as strings
(tests/test_layers.py)."""
