"""Rendering: the GL platform and context, EGL devices, the pyrender subclasses, lighting, upload-ready
meshes, the Renderer, one worker's context and the rendered, test and val frames. May import scene and the layers
below it, not fusion, run or tools (tests/test_layers.py)."""
