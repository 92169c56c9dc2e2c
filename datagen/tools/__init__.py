"""Working with a finished dataset: datagen inspect, export-pvnet, the shipped examples. May import run and the
layers below it; only datagen.cli is above (tests/test_layers.py)."""
