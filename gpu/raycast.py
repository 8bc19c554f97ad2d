"""The ray-casting pass and the gradient pass it shades with."""

from __future__ import annotations

import time
from dataclasses import fields

import numpy as np
import moderngl

from ..modes import MODES
from ..request import RenderRequest, Shading
from . import adaptive as adaptive_sampling
from . import gradient_opacity
from .blocks import dilated
from .gradient_opacity import GRADIENT_SCALE  # the stored magnitude's scale (named here by tests)
from .shaderlib import ProgramCache, run_on_blocks, set_uniform
from .variant import COMPOSITES, slice_defines  # noqa: F401  (gpu/variant.py; named here by tests and docs)
from .variant import variant as program_variant
from .volume_gpu import VolumeGPU

# A frame is dispatched in bands of rows (RendererConfig.dispatch_band_rows).
# moderngl keeps the GIL while a dispatch runs (on llvmpipe the whole compute
# job runs inside the call), so between bands the render thread lets go of
# it: the service's event loop can accept and answer requests while a large
# frame renders.  The work-group shape is RendererConfig.raycast_local_size.

class GradientPass:
    """Per-volume gradient texture (RGBA16F: -gradient + magnitude, gradient.comp), computed block by block as
    transfer functions need it.

    The shading reads the gradient only where a segment has opacity, which is inside the
    TF's occupied skip blocks or within a sample step of one; so `cover` computes the occupied
    blocks and their neighbours (one block of margin: steps up to a block long) that are not
    yet done, and remembers them in the texture's `extra` (a bool per skip block).  A CT-Bone
    frame of a 512x512x400 CT waited 10 s on llvmpipe for the whole volume's gradient."""

    def __init__(self, programs: ProgramCache, run_z: int | None = None, run_y: int = 2):
        self.programs = programs
        self.run_y = run_y  # rows along y an invocation computes: gradient.comp's 2 (1 before, bench/gradient_tiled.py)
        self.run_z = run_z  # voxels along z an invocation computes (gradient.comp); None: a block's

    def create(self, vgpu: VolumeGPU) -> moderngl.Texture3D:
        tex = self.programs.ctx.texture3d(vgpu.shape, 4, dtype="f2")
        tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        tex.repeat_x = tex.repeat_y = tex.repeat_z = False
        tex.extra = np.zeros(vgpu.skip_blocks.vmin.shape, bool)  # computed, per skip block (z, y, x)
        return tex

    def cover(self, tex: moderngl.Texture3D, vgpu: VolumeGPU, occupied: np.ndarray) -> None:
        """Compute the gradient in the `occupied` skip blocks (bool (z, y, x)) and around them."""
        missing = dilated(occupied) & ~tex.extra
        if not missing.any():
            return
        def bind(prog):
            vgpu.texture.use(0)
            set_uniform(prog, "u_volume", 0)
            set_uniform(prog, "u_volume_size", tuple(vgpu.shape))
            set_uniform(prog, "u_spacing_mm", tuple(float(s) for s in vgpu.spacing))
            set_uniform(prog, "u_magnitude_scale", GRADIENT_SCALE)
            tex.bind_to_image(0, read=False, write=True)

        run_on_blocks(self.programs, "gradient.comp", missing, vgpu.skip_blocks.block, bind,
                      run_z=self.run_z or vgpu.skip_blocks.block, run_y=self.run_y)
        tex.extra |= missing


class RaycastPass:
    def __init__(self, programs: ProgramCache, local_size: tuple[int, int] = (8, 8), band_rows: int = 64,
                 exact_shadows: bool = False):
        self.programs = programs
        self.local_size = tuple(int(v) for v in local_size)
        self.band_rows = int(band_rows)
        self.exact_shadows = exact_shadows  # reference renders: see Renderer(exact_shadows=)
        self._targets: dict[tuple[int, int], moderngl.Texture] = {}
        self._rays: tuple[tuple, dict] | None = None  # (what they depend on, the latest view's rays)

    def rays(self, vgpu: VolumeGPU, request: RenderRequest) -> dict:
        """The frame's camera rays (Camera.rays over the volume, framed by the TF's visible parts),
        worked out once a view: every pass of an averaged frame, its idle slices and the frame's
        `view` (gpu/renderer.py) share them."""
        framing = vgpu.tf_textures(request.tf).framing
        key = (request.camera, tuple(float(e) for e in vgpu.extent_mm), request.width, request.height, framing)
        if self._rays is None or self._rays[0] != key:
            self._rays = (key, request.camera.rays(vgpu.extent_mm, request.width, request.height, framing=framing))
        return self._rays[1]

    def target(self, width: int, height: int) -> moderngl.Texture:
        tex = self._targets.get((width, height))
        if tex is None:
            # Keep a few sizes (viewer drag frames and still frames).
            if len(self._targets) >= 4:
                self._targets.pop(next(iter(self._targets))).release()
            tex = self.programs.ctx.texture((width, height), 4, dtype="f1")
            self._targets[(width, height)] = tex
        return tex

    def run(self, vgpu: VolumeGPU, request: RenderRequest, gradient=None, illumination=None,
            composite: str = "dvr", preintegrate: bool = True, baked=None, prelit=None, target=None,
            rows: tuple[int, int] | None = None) -> moderngl.Texture:
        """Cast the frame into `target` (default: the kept target of its size); `rows`: only the
        bands from rows[0] up to rows[1] (an idle pass cast in slices, gpu/renderer.py)."""
        adaptive = request.adaptive_tolerance > 0
        prog = self._program(vgpu, request, gradient, illumination, composite, preintegrate, baked, prelit,
                             {"PIXEL_LIST": 1} if adaptive else {})
        w, h = request.width, request.height
        target = self.target(w, h) if target is None else target
        if adaptive:
            coarse = self._cast_list(prog, adaptive_sampling.coarse_pixels(w, h))
            image, todo = adaptive_sampling.upsample(
                w, h, adaptive_sampling.coarse_image(w, h, coarse), int(request.adaptive_tolerance))
            adaptive_sampling.fill(image, todo, self._cast_list(prog, todo))
            target.write(np.ascontiguousarray(image[::-1]))  # row 0 of the texture: the top of the view
            return target
        target.bind_to_image(0, read=False, write=True)
        lx, ly = self.local_size
        first, last = rows if rows is not None else (0, h)
        last = min(last, h)
        for row in range(first, last, self.band_rows):
            set_uniform(prog, "u_first_row", row)
            prog.run(-(-w // lx), -(-min(self.band_rows, last - row) // ly))
            time.sleep(0)
        return target

    def _cast_list(self, prog, pixels: np.ndarray) -> np.ndarray:
        """Cast the packed pixels (gpu/adaptive.py) in dispatches of about a band's rays;
        their colours (packUnorm4x8 words), in the same order."""
        n = len(pixels)
        if n == 0:
            return np.zeros(0, np.uint32)
        ctx = self.programs.ctx
        pixel_buf = ctx.buffer(np.ascontiguousarray(pixels, np.uint32).tobytes())
        colour_buf = ctx.buffer(reserve=4 * n)
        pixel_buf.bind_to_storage_buffer(3)
        colour_buf.bind_to_storage_buffer(4)
        set_uniform(prog, "u_pixel_count", n)
        per_dispatch = 64 * max(1, self.band_rows * 8)  # about a band of a 512-wide frame
        for first in range(0, n, per_dispatch):
            set_uniform(prog, "u_first_pixel", first)
            prog.run(-(-min(per_dispatch, n - first) // 64))
            time.sleep(0)
        ctx.memory_barrier()
        out = np.frombuffer(colour_buf.read(), np.uint32).copy()
        pixel_buf.release()
        colour_buf.release()
        return out

    def _program(self, vgpu: VolumeGPU, request: RenderRequest, gradient, illumination, composite: str,
                 preintegrate: bool, baked, prelit, variant: dict):
        """The ray caster's program for the request, its textures bound and uniforms set."""
        defines = {**variant, "LOCAL_X": self.local_size[0], "LOCAL_Y": self.local_size[1],
                   **program_variant(request.mode, illumination, request, vgpu=vgpu, composite=composite,
                                     preintegrate=preintegrate, prelit=prelit, combined=baked is not None,
                                     exact_shadows=self.exact_shadows)}
        prog = self.programs.compute("raycast.comp", defines)
        tables = vgpu.tf_textures(request.tf)
        step_mm = float(vgpu.spacing.min() / max(request.samples_per_voxel, 1e-3))
        # A thick-slice filter's cubic reads reach past a block's one-voxel apron, and Catmull-Rom's
        # overshoot past its range: in 2^3 leap blocks that hid up to 18 grey levels of a surface
        # (tests/test_raycast.py); those frames leap in the 8^3 skip blocks, as before fdab516.
        fine = "SLICE_FILTER" not in defines
        lut, occ_tex = tables.lookup, tables.leap_texture if fine else tables.occupancy_texture
        preint = vgpu.alpha_table(request.tf, step_mm)
        vgpu.texture.use(0)
        lut.use(1)
        preint.use(2)
        occ_tex.use(3)
        unit = 4
        if gradient is not None:
            gradient.use(unit)
            set_uniform(prog, "u_gradient", unit)
            unit += 1
        for name, u in (("u_volume", 0), ("u_tf", 1), ("u_preint", 2), ("u_occupancy", 3)):
            set_uniform(prog, name, u)
        if "GRADIENT_OPACITY" in defines:
            unit = gradient_opacity.bind(prog, unit, vgpu, request.tf)
        if illumination is not None:
            unit = illumination.bind(prog, unit)
        if prelit is not None:
            prelit_tex, light_scale = prelit
            prelit_tex.use(unit)
            set_uniform(prog, "u_prelit", unit)
            set_uniform(prog, "u_light_scale", float(light_scale))
            unit += 1
        elif baked is not None:
            baked.use(unit)
            set_uniform(prog, "u_combined_atlas", unit)
            set_uniform(prog, "u_unoccluded_light",
                        (MODES[request.mode].unoccluded_light(request.shading),) * 3)
            unit += 1
        if "LABELS" in defines:  # a segmentation's textures (gpu/labels.py)
            unit = request.tf.bind_labels(prog, unit)

        w, h = request.width, request.height
        rays = self.rays(vgpu, request)
        values = {
            "u_size": (w, h),
            "u_extent_mm": tuple(float(e) for e in vgpu.extent_mm),
            "u_eye_world": tuple(float(v) for v in rays["eye"]),
            "u_right_world": tuple(float(v) for v in rays["right"]),
            "u_up_world": tuple(float(v) for v in rays["up"]),
            "u_forward_world": tuple(float(v) for v in rays["forward"]),
            "u_half": (float(rays["half_w"]), float(rays["half_h"])),
            "u_orthographic": bool(rays["orthographic"]),
            "u_clip_min_tex": tuple(float(c) for c in request.clip_min),
            "u_clip_max_tex": tuple(float(c) for c in request.clip_max),
            "u_occupied_min_tex": tables.occupied_box[0],
            "u_occupied_max_tex": tables.occupied_box[1],
            "u_step_mm": step_mm,
            "u_seed": int(request.seed) & 0xFFFFFFFF,
            "u_pixel_offset": tuple(float(v) for v in request.pixel_offset),
            "u_volume_size": tuple(int(n) for n in vgpu.shape),
            "u_block": int((vgpu.leap_blocks if fine else vgpu.skip_blocks).block),
            "u_background": tuple(float(c) for c in request.background),
            # the TF's largest opacity per mm (shading.glsl projected())
            "u_tf_alpha_max": float(max(min(float(request.tf.points[:, 4].max()), 0.999), 1e-6)),
            "u_light_world": request.light.direction,
            # every per-frame intensity is the uniform u_<field> (shaders/include/shading.glsl)
            **{f"u_{f.name}": float(getattr(request.shading, f.name)) for f in fields(Shading)},
        }
        if self.exact_shadows:
            values["u_shadow_light_mm"] = values["u_light_world"]
            # half the finest voxel spacing: enough for the reference (a much finer step, 0.125 mm,
            # made llvmpipe drop whole tiles of samples on the CT head, cause not found)
            values["u_shadow_step_mm"] = 0.5 * float(vgpu.spacing.min())
            values["u_surface_offset_mm"] = illumination.surface_offset_mm if illumination is not None else 0.0
        for name, value in values.items():
            set_uniform(prog, name, value)
        return prog

    @property
    def nbytes(self) -> int:
        """The frame targets kept (RGBA8)."""
        return sum(t.width * t.height * 4 for t in self._targets.values())

    def release(self) -> None:
        for tex in self._targets.values():
            tex.release()
        self._targets.clear()


def read_rgba(texture: moderngl.Texture) -> np.ndarray:
    w, h = texture.size
    return np.frombuffer(texture.read(), np.uint8).reshape(h, w, 4)
