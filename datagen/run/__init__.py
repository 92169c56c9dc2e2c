"""Making a dataset: input digests, shards and seeds, dataset.yaml and resume, the driver, dask. May import
fusion and the layers below it, not tools (tests/test_layers.py)."""
