"""Evaluation: the chain scored against the truth, reports and overlays, BOP19 CSVs. May import infer and the
layers below it and datagen, not train or above (tests/test_layers.py)."""
