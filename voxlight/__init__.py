"""voxlight: headless direct volume rendering of CT and MR with illumination.

Plain-Python parts (volumes, loaders, transfer functions, cameras, request
types) live here; everything that touches OpenGL is in `voxlight.gpu`, the
HTTP layer in `voxlight.service`.
"""

__version__ = "0.1.0"
