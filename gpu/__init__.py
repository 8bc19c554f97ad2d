"""Everything that touches OpenGL. Never imports voxlight.service."""
