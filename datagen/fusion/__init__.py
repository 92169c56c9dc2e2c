"""Fusion: the cut-out source pool, exact placement by camera rotation, blending and fused frames. May import
render and the layers below it, not run or tools (tests/test_layers.py)."""
