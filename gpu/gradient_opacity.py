"""Gradient opacity on the GPU (`TransferFunction.gradient_opacity`): its factor tabled over the
gradient texture's stored magnitude, and its binding, shared by the ray caster and the
pre-classification of the illumination passes so that both scale a voxel's extinction alike
(shadows and LAO see the matter the frame shows).

The gradient texture (gradient.comp) stores w = |grad t| * GRADIENT_SCALE clamped to 1, t the
normalised value, so w = 1 stands for (vmax - vmin) / GRADIENT_SCALE of the volume's units per
mm (CT over -1024..3071 HU: 512 HU/mm); the table's entry i is the factor at magnitude
i / (TABLE_SIZE - 1) of that, and a larger magnitude reads the last entry.
"""

from __future__ import annotations

import moderngl
import numpy as np

from .shaderlib import set_uniform

GRADIENT_SCALE = 8.0  # |grad| of 1/8 normalised units per mm saturates the stored magnitude
TABLE_SIZE = 256
"""Entries of the factor's table: the GRADIENT_OPACITY define, include/volume.glsl gradient_factor()."""


def applies(tf, composite: str = "dvr") -> bool:
    """Whether a frame of `tf` composited so has gradient opacity (the projections show values)."""
    return getattr(tf, "gradient_opacity", None) is not None and composite == "dvr"


def max_magnitude(vgpu) -> float:
    """The gradient magnitude (the volume's units per mm) the stored magnitude 1 stands for."""
    return float(vgpu.vmax - vgpu.vmin) / GRADIENT_SCALE


def bind(prog, unit: int, vgpu, tf) -> int:
    """Bind the TF's factor table (built once per TF and volume) to `unit` and set the magnitude
    scale; returns the next free unit."""
    def build():
        table = np.ascontiguousarray(tf.gradient_opacity_table(max_magnitude(vgpu), TABLE_SIZE), np.float32)
        # a (n, 1, 1) 3D texture: the volume's per-TF textures (VolumeGPU.derived) are 3D
        tex = vgpu.ctx.texture3d((TABLE_SIZE, 1, 1), 1, table.tobytes(), dtype="f4")
        tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        tex.repeat_x = tex.repeat_y = tex.repeat_z = False
        return tex

    vgpu.derived(tf.key, "gradient_opacity", build).use(unit)
    set_uniform(prog, "u_gradient_opacity", unit)
    set_uniform(prog, "u_magnitude_scale", GRADIENT_SCALE)
    return unit + 1
