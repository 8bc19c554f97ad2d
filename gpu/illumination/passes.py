"""The illumination compute passes (shaders/lao.comp, shadow_sweep.comp, shadow_local.comp,
shadow_global.comp, shadow_brute.comp, scatter.comp) as small functions over
a Layout.  All integrals are in mm with the TF's extinction sigma(x) per mm
(sampled trilinearly from the value texture, then through the TF table), and
sigma = 0 outside the volume box (with a `medium_box`, outside the crop box:
IlluminationParams.crop_illumination; the cut-away matter then neither occludes nor
scatters).  tests/illum_reference.py implements the same sums in numpy.

LAO (per point x, directions w_j of sphere.direction_set(K), j < K)::

    ray samples  q_k = x + (k + 1/2) dt w_j,  k < n,  n = ceil(R / step),  dt = R / n
    tau_k  = sum_{m <= k} sigma(q_m) dt                (optical depth up to q_k)
    A_j    = exp(-tau_{n-1})                           (contribution "boundary")
           | (1/n) sum_k exp(-tau_k)                   (contribution "uniform": light
                                                        distributed evenly along the ray)
    E_j    = sum_k exp(-tau_{k-1}) (1 - exp(-sigma(q_k) dt)) w_e(t(q_k)) rgb(q_k)
    LAO(x) = (1/K) sum_j (A_j + strength * E_j)        (rgb; grey without emission)

  with w_e(t) = clamp((t - t_e) / 0.05, 0, 1): only material whose normalised
  value t is above the emissive threshold t_e glows, in its TF colour
  (t_e = 0.75 of the volume's value range by default: metal and dense bone in
  CT).  E_j is front-to-back emission-absorption compositing, so it is <= 1.

Shadow volume (directional light, l = unit vector towards the light; grid
points x of the shadow grid; d(x) = distance to the box boundary along l)::

    brute force  T(x) = exp(-sum_{k<n} sigma(x + (k+1/2) h l) h),  n = ceil(d/step), h = d/n
    sweep        T(x) = T~(x + L l) exp(-sum_{k<m} sigma(x + (k+1/2) L/m l) L/m)   (the default)
    pass 1       tau_seg(x) = same sum as brute force over [0, min(L_seg, d(x))]
    pass 2       T(x) = exp(-sum_{j < ceil(d(x)/L_seg)} tau_seg~(x + j L_seg l))

  The sweep goes slice by slice across the grid from the light's side: L is the path
  from a slice to the next one towards the light, m = ceil(L / step), and T~ the bilinear
  interpolation of the slice swept before (1 beyond the box and at the faces the light
  leaves through); one fetch of T~ and m of sigma per cell, whatever the path length, so
  the grid can have the volume's resolution.  Its resampling from slice to slice blurs
  penumbrae the farther they are from what casts them.  Local piecewise integration (Hernell
  et al.; pass 1, pass 2, tau_seg~ the trilinear interpolation of the pass-1 grid) costs
  about L_seg / step + d / L_seg fetches a cell.

First-order scattering (phase-weighted average over M in-scattering
directions w_j = fibonacci_set(M, pole=l))::

    S(x) = sum_j p_HG(l . w_j; g) T_loc(x, x + R w_j) T_shadow~(x + R w_j) / sum_j p_HG(l . w_j; g)
    T_loc(x, y) = exp(-optical depth of [x, y])        (same marching as LAO)

  i.e. global light at the points of a local sphere, scattered at those points
  towards x by the Henyey-Greenstein phase function (the light travels along
  -l, the scattered light along -w_j, so cos(theta) = l . w_j; g > 0 favours
  light from the light's side), attenuated back to x.  The weights are
  normalised so that a transparent neighbourhood under uniform light gives
  S = T_shadow.
"""

from __future__ import annotations

import math
import weakref

import moderngl
import numpy as np

from ...cache_keys import IlluminationConfig
from .. import gradient_opacity
from ..shaderlib import COMMON_DEFINES, ProgramCache, run_on_blocks, set_uniform
from .layout import CHUNK, MAX_DISPATCH, Layout

EMIT_THRESHOLD = IlluminationConfig().emission_threshold


TARGET_UNIT = 15  # texture unit of the target table (clear of every pass's inputs)


def _cell_shifts(cells) -> tuple[int, int, int]:
    """log2 of a box's edges when all are powers of two, else (-1, -1, -1) (illum_pass.glsl
    u_cell_shift: an atlas block's interior is indexed with shifts, not divisions)."""
    if all(int(c) > 0 and int(c) & (int(c) - 1) == 0 for c in cells):
        return tuple(int(c).bit_length() - 1 for c in cells)
    return (-1, -1, -1)


def dispatch(prog, layout: Layout, part: str = "interior", span: tuple[int, int] | None = None) -> None:
    """Run `prog` over the cells of every target of `layout` (chunked dispatches).

    part: "interior" (what the passes evaluate: an atlas block's cells without the
    apron, all cells of a dense grid), "all" (apron included: fill) or "apron"
    (the apron cells only, shaders/illum_apron.comp's apron_item: one work group
    row per target).  span: only items [first, end) of a dense layout's cells
    (a pass spread over several idle slices)."""
    if span is not None and (layout.kind != "dense" or part != "interior"):
        raise ValueError("span is for the cells of a dense layout")
    set_uniform(prog, "u_targets", TARGET_UNIT)
    set_uniform(prog, "u_grid", tuple(float(v) for v in layout.grid))
    for g in layout.groups:
        g.table.use(TARGET_UNIT)
        if part == "apron":
            per = g.items // g.count - g.interior_items // g.count
            if per == 0:
                continue
            set_uniform(prog, "u_cells", tuple(int(c) for c in g.cells))
            for first in range(0, g.count, MAX_DISPATCH):
                set_uniform(prog, "u_first", first)
                prog.run(-(-per // 64), min(MAX_DISPATCH, g.count - first), 1)
            continue
        if part == "interior":
            cells, cell0, total = g.interior, g.apron, g.interior_items
        elif part == "all":
            cells, cell0, total = g.cells, 0, g.items
        else:
            raise ValueError(f"unknown part {part!r}")
        set_uniform(prog, "u_cells", tuple(int(c) for c in cells))
        set_uniform(prog, "u_cell0", int(cell0))
        set_uniform(prog, "u_cell_shift", _cell_shifts(cells))
        lo, hi = (0, total) if span is None else (max(0, span[0]), min(total, span[1]))
        for first in range(lo, hi, CHUNK):
            end = min(hi, first + CHUNK)
            set_uniform(prog, "u_first", first)
            set_uniform(prog, "u_end", end)
            prog.run(-(-(end - first) // 64), 1, 1)
    layout_ctx = prog.ctx
    layout_ctx.memory_barrier()


def fill_aprons(programs: ProgramCache, layout: Layout, tex, fmt: str = "r16f") -> None:
    """Copy every atlas block's apron from interior cells (shaders/illum_apron.comp; the
    rule is in layout.py's docstring).  Run after each pass over a layout's interior;
    nothing to do for a dense layout."""
    if not any(g.apron for g in layout.groups):
        return
    prog = programs.compute("illum_apron.comp", {"APRON_FORMAT": fmt})
    layout.index.use(0)
    set_uniform(prog, "u_index", 0)
    set_uniform(prog, "u_block", float(layout.block))
    tex.bind_to_image(0, read=True, write=True)
    dispatch(prog, layout, "apron")


def default_filter_mm(vgpu) -> float:
    """IlluminationConfig's anti-aliasing box of the pre-classification, in mm of this volume."""
    return IlluminationConfig().classify_filter_voxels * float(min(vgpu.spacing))


def sigma_volume(programs: ProgramCache, vgpu, tf, filter_mm: float | None = None) -> moderngl.Texture3D:
    """The TF's extinction at every voxel (R16F, linear filtering), built once per TF, by
    classifying only the skip blocks where the TF can give any (`classified_blocks`: 0.24-0.34
    of a 512x512x275 CT's for CT-AAA, CT-Bone, CT-Muscle; 2.6-4.0 s instead of 9.1-12.0 s at
    load 13).

    The illumination passes sample this pre-classified volume: one texture
    fetch a sample instead of the value fetch plus the TF lookup.  (The ray
    caster keeps post-classification and pre-integration for the picture.)
    Anti-aliased across the local gradient over a box of `filter_mm` (IlluminationConfig
    classify_filter_voxels; 0: each voxel's value classified alone).  A TF's gradient opacity
    scales it as the ray caster scales a sample's (gpu/gradient_opacity.py)."""
    width = default_filter_mm(vgpu) if filter_mm is None else float(filter_mm)

    def build():
        n = COMMON_DEFINES["CUMULATIVE_SIZE"]
        table = np.ascontiguousarray(tf.cumulative_extinction_table(vgpu.vmin, vgpu.vmax, n), np.float32)
        cumulative = programs.ctx.texture((n, 1), 1, table.tobytes(), dtype="f4")
        cumulative.filter = (moderngl.LINEAR, moderngl.LINEAR)
        cumulative.repeat_x = cumulative.repeat_y = False
        tex = programs.ctx.texture3d(vgpu.shape, 1, dtype="f2")
        tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        tex.repeat_x = tex.repeat_y = tex.repeat_z = False
        nx, ny, nz = vgpu.shape
        slab = max(1, (1 << 22) // (nx * ny))
        for z in range(0, nz, slab):  # 0 (R16F) where no block is classified
            depth = min(slab, nz - z)
            tex.write(bytes(2 * nx * ny * depth), viewport=(0, 0, z, nx, ny, depth))

        def bind(prog):
            vgpu.texture.use(0)
            vgpu.tf_textures(tf)[0].use(1)
            cumulative.use(2)
            set_uniform(prog, "u_volume", 0)
            set_uniform(prog, "u_tf", 1)
            set_uniform(prog, "u_cumulative", 2)
            set_uniform(prog, "u_size", tuple(int(n) for n in vgpu.shape))
            set_uniform(prog, "u_spacing_mm", tuple(float(s) for s in vgpu.spacing))
            set_uniform(prog, "u_filter_mm", width)
            if with_gradient:
                gradient_opacity.bind(prog, 3, vgpu, tf)
            tex.bind_to_image(0, read=False, write=True)

        with_gradient = gradient_opacity.applies(tf)
        run_on_blocks(programs, "classify.comp", classified_blocks(vgpu, tf, width), vgpu.skip_blocks.block, bind,
                      {"GRADIENT_OPACITY": gradient_opacity.TABLE_SIZE} if with_gradient else None)
        cumulative.release()
        if hasattr(tf, "add_extinction"):  # a segmentation's labels take part (gpu/labels.py LabelledTF)
            tf.add_extinction(tex)
        return tex
    return vgpu.derived(tf.key, f"sigma:{width:.6g}", build)


def classified_blocks(vgpu, tf, filter_mm: float) -> np.ndarray:
    """bool per skip block (z, y, x): where classify.comp can give a voxel any extinction.  A
    voxel's filtered interval [t - d, t + d] has d = |grad t| filter_mm / 2 at most, and its
    central differences stay within the block and its one-voxel apron, so the interval lies
    within the block's [vmin - r, vmax + r], r = (vmax - vmin) filter_mm |1 / (2 spacing)| / 2;
    widened further by the lookup table's filtering and two bins of the cumulative table.
    Elsewhere classifying gives 0, which the cleared texture holds (tests/test_large_volumes.py
    checks it bit for bit against classifying every voxel)."""
    table = vgpu.skip_blocks
    reach = 0.5 * float(filter_mm) * float(np.linalg.norm(0.5 / vgpu.spacing)) * (table.vmax - table.vmin)
    pad = vgpu.table_margin + 2.0 * (vgpu.vmax - vgpu.vmin) / (COMMON_DEFINES["CUMULATIVE_SIZE"] - 1)
    lo, hi = (table.vmin - reach).ravel(), (table.vmax + reach).ravel()
    return tf.max_alpha_in(lo, hi, pad=pad).reshape(table.vmin.shape) > 0


SIGMA_UNIT = 7  # clear of the units the passes bind their own inputs to


def _program(programs: ProgramCache, name: str, defines: dict | None = None, medium_box=None):
    """A pass's program; with a `medium_box` ((near, far) corners, 0..1 per axis) its variant whose
    medium is that box (shaders/include/illum_pass.glsl MEDIUM_BOX; _bind_volume sets the box)."""
    return programs.compute(name, {**(defines or {}), **({"MEDIUM_BOX": 1} if medium_box is not None else {})})


def _bind_volume(prog, vgpu, tf, programs: ProgramCache, unit: int = 0, filter_mm: float | None = None,
                 surface_offset_mm: float = 0.0, medium_box=None) -> None:
    sigma = sigma_volume(programs, vgpu, tf, filter_mm)  # (may build it, using units 0 to 2)
    lut = vgpu.tf_textures(tf)[0]
    vgpu.texture.use(unit)
    lut.use(unit + 1)
    sigma.use(SIGMA_UNIT)
    set_uniform(prog, "u_volume", unit)
    set_uniform(prog, "u_tf", unit + 1)
    set_uniform(prog, "u_sigma", SIGMA_UNIT)
    set_uniform(prog, "u_extent_mm", tuple(float(v) for v in vgpu.extent_mm))
    set_uniform(prog, "u_surface_offset_mm", float(surface_offset_mm))
    if medium_box is not None:
        set_uniform(prog, "u_medium_min", tuple(float(c) for c in medium_box[0]))
        set_uniform(prog, "u_medium_max", tuple(float(c) for c in medium_box[1]))


def ray_samples(length_mm: float, step_mm: float) -> int:
    return max(1, int(math.ceil(length_mm / step_mm - 1e-9)))


DIR_BATCH = 64  # directions per dispatch: the u_dirs uniform array of shaders/include/sphere.glsl


def direction_table(dirs: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(n, 4) float32: xyz = direction, w = weight; the passes hand a batch of it to the shader."""
    raw = np.zeros((len(dirs), 4), np.float32)
    raw[:, :3] = dirs
    raw[:, 3] = 1.0 if weights is None else weights
    return raw


def _direction_batches(prog, table: np.ndarray, first: int, count: int):
    """Split [first, first + count) into dispatches of at most DIR_BATCH directions, setting
    each one's u_dirs / u_dir_first / u_dir_count; yields (first, count) of each."""
    for start in range(first, first + count, DIR_BATCH):
        n = min(DIR_BATCH, first + count - start)
        batch = np.zeros((DIR_BATCH, 4), np.float32)
        batch[:n] = table[start:start + n]
        prog["u_dirs"].write(batch.tobytes())
        set_uniform(prog, "u_dir_first", int(start))
        set_uniform(prog, "u_dir_count", int(n))
        yield start, n


def lao_format(emission: bool) -> tuple[int, str, str]:
    """(components, moderngl dtype, GLSL image format) of an LAO field."""
    return (4, "f2", "rgba16f") if emission else (1, "f2", "r16f")


def fill(programs: ProgramCache, layout: Layout, tex, value, fmt: str = "r16f") -> None:
    prog = programs.compute("illum_fill.comp", {"FILL_FORMAT": fmt})
    v = tuple(float(x) for x in (list(value) + [0, 0, 0, 0])[:4]) if np.ndim(value) else (float(value),) * 4
    set_uniform(prog, "u_value", v)
    tex.bind_to_image(0, read=False, write=True)
    dispatch(prog, layout, "all")


SHIFT_UNIT = 8  # the surface shift texture of the LAO and scattering passes


def surface_shift(programs: ProgramCache, vgpu, tf, layout: Layout, surface_offset_mm: float,
                  filter_mm: float | None = None, medium_box=None):
    """Each interior cell's move to its surface point (shaders/surface_shift.comp), an RGBA16F
    texture of the layout's shape; None when the offset is 0 (the passes then read the cell)."""
    if surface_offset_mm <= 0.0:
        return None
    out = layout.texture(programs.ctx, 4, "f2")
    out.filter = (moderngl.NEAREST, moderngl.NEAREST)
    prog = _program(programs, "surface_shift.comp", medium_box=medium_box)
    _bind_volume(prog, vgpu, tf, programs, filter_mm=filter_mm, surface_offset_mm=surface_offset_mm,
                 medium_box=medium_box)
    out.bind_to_image(0, read=False, write=True)
    dispatch(prog, layout)
    return out


def _shifted_pass(programs: ProgramCache, name: str, defines: dict, vgpu, tf, layout: Layout, filter_mm,
                  surface_offset_mm: float, shift, medium_box=None):
    """`name`'s program with its volume bound and, where the offset is on, the cells' surface
    shift bound: `shift`, or one made here (returned in the list: the caller releases it)."""
    made = []
    if shift is None and surface_offset_mm > 0.0:
        shift = surface_shift(programs, vgpu, tf, layout, surface_offset_mm, filter_mm, medium_box)
        made.append(shift)
    prog = _program(programs, name, {**defines, **({"SURFACE_SHIFT": 1} if shift is not None else {})}, medium_box)
    _bind_volume(prog, vgpu, tf, programs, filter_mm=filter_mm, surface_offset_mm=surface_offset_mm,
                 medium_box=medium_box)
    if shift is not None:
        shift.use(SHIFT_UNIT)
        set_uniform(prog, "u_surface_shift", SHIFT_UNIT)
    return prog, made


def lao(programs: ProgramCache, vgpu, tf, layout: Layout, out_tex, dirs: np.ndarray,
        first: int, count: int, radius_mm: float, step_mm: float, *, offset_mm: float = 0.0,
        uniform_contribution: bool = False,
        emission: bool = False, emission_strength: float = 1.0,
        emission_threshold: float = EMIT_THRESHOLD, aprons: bool = True, filter_mm: float | None = None,
        surface_offset_mm: float = 0.0, surface_shift=None, medium_box=None) -> None:
    """Fold directions [first, first + count) into the running LAO average at the layout's
    interior cells (each evaluated at its surface point: `surface_shift`, made here if not given),
    then (aprons) copy the atlas aprons from them."""
    fmt = lao_format(emission)[2]
    defines = {"LAO_FORMAT": fmt}
    if emission:
        defines["LAO_EMISSION"] = 1
    if uniform_contribution:
        defines["LAO_UNIFORM"] = 1
    prog, made = _shifted_pass(programs, "lao.comp", defines, vgpu, tf, layout, filter_mm, surface_offset_mm,
                               surface_shift, medium_box)
    out_tex.bind_to_image(0, read=True, write=True)
    set_uniform(prog, "u_radius_mm", float(radius_mm))
    set_uniform(prog, "u_offset_mm", float(offset_mm))
    set_uniform(prog, "u_nsamples", ray_samples(radius_mm - offset_mm, step_mm))
    set_uniform(prog, "u_emit_strength", float(emission_strength) if emission else 0.0)
    set_uniform(prog, "u_emit_threshold", float(emission_threshold))
    for _ in _direction_batches(prog, dirs, first, count):
        dispatch(prog, layout)
    for t in made:
        t.release()
    if aprons:
        fill_aprons(programs, layout, out_tex, fmt)


def shadow_segments(programs: ProgramCache, vgpu, tf, grid: Layout, seg_tex, light: np.ndarray,
                    segment_mm: float, step_mm: float, filter_mm: float | None = None, medium_box=None) -> None:
    prog = _program(programs, "shadow_local.comp", medium_box=medium_box)
    _bind_volume(prog, vgpu, tf, programs, filter_mm=filter_mm, medium_box=medium_box)
    seg_tex.bind_to_image(0, read=False, write=True)
    set_uniform(prog, "u_light", tuple(float(v) for v in light))
    set_uniform(prog, "u_seg_mm", float(segment_mm))
    set_uniform(prog, "u_step_mm", float(step_mm))
    dispatch(prog, grid)


def shadow_composite(programs: ProgramCache, vgpu, grid: Layout, seg_tex, shadow_tex, light: np.ndarray,
                     segment_mm: float) -> None:
    prog = programs.compute("shadow_global.comp")
    seg_tex.use(0)
    set_uniform(prog, "u_segments", 0)
    set_uniform(prog, "u_extent_mm", tuple(float(v) for v in vgpu.extent_mm))
    shadow_tex.bind_to_image(0, read=False, write=True)
    set_uniform(prog, "u_light", tuple(float(v) for v in light))
    set_uniform(prog, "u_seg_mm", float(segment_mm))
    dispatch(prog, grid)


SWEEP_MIN_SHARE = 0.5  # sweep across z (or y) while the light crosses at least half as many cells per mm along it


def sweep_axis(dims, extent_mm, light: np.ndarray) -> tuple[int, float]:
    """The sweep's axis (the light crosses the most grid cells per mm along it, so that the
    lateral shift from one slice to the next is at most one cell) and the path length in mm
    from one slice to the next."""
    cells_per_mm = np.abs(np.asarray(light, np.float64)) * np.asarray(dims, np.float64) / np.asarray(extent_mm,
                                                                                                   np.float64)
    axis = int(np.argmax(cells_per_mm))
    # Slices across the slowest memory axis (z, then y) keep each dispatch's texels together:
    # several times faster on llvmpipe than slices across x.  The lateral shift may then
    # reach two cells a slice, which the bilinear fetch follows.
    for k in (2, 1):
        if cells_per_mm[k] >= SWEEP_MIN_SHARE * cells_per_mm[axis]:
            axis = k
            break
    return axis, 1.0 / float(cells_per_mm[axis])


class ShadowSweep:
    """A shadow volume being swept (shaders/shadow_sweep.comp), a few slices at a time: one
    dispatch a slice of the grid, the slice nearest the light first; the extinction along each
    cell's path to the next slice sampled at `step_mm` at most.  `run(n)` sweeps the next n
    slices (all of them by default); `release()` frees the two slice textures it works with."""

    def __init__(self, programs: ProgramCache, vgpu, tf, grid: Layout, shadow_tex, light: np.ndarray,
                 step_mm: float, filter_mm: float | None = None, medium_box=None):
        self.programs, self.vgpu, self.tf, self.tex = programs, vgpu, tf, shadow_tex
        self.filter_mm, self.medium_box = filter_mm, medium_box
        self.light = np.asarray(light, np.float64)
        self.dims = tuple(int(d) for d in grid.dims)
        self.axis, self.slice_mm = sweep_axis(self.dims, vgpu.extent_mm, self.light)
        n = self.dims[self.axis]
        self.order = list(range(n - 1, -1, -1) if self.light[self.axis] > 0 else range(n))
        self.swept = 0
        self.step_mm = float(step_mm)
        a, b = [k for k in range(3) if k != self.axis]
        self._slices = []
        for _ in range(2):  # ping-pong: the slice swept last, the one being swept
            t = programs.ctx.texture((self.dims[a], self.dims[b]), 1, dtype="f4")
            self._slices.append(t)
        # bilinear, border 1: the light is unobstructed beyond the box
        self._sampler = programs.ctx.sampler(repeat_x=False, repeat_y=False, border_color=(1.0, 1.0, 1.0, 1.0),
                                             filter=(moderngl.LINEAR, moderngl.LINEAR))
        self.items = self.dims[a] * self.dims[b]

    @property
    def total(self) -> int:
        return len(self.order)

    @property
    def remaining(self) -> int:
        return self.total - self.swept

    @property
    def done(self) -> bool:
        return self.swept >= self.total

    @property
    def nbytes(self) -> int:
        return sum(t.width * t.height * 4 for t in self._slices)

    def run(self, slices: int | None = None) -> int:
        """Sweep the next `slices` slices (None: the rest); returns how many were swept."""
        n = self.remaining if slices is None else max(0, min(int(slices), self.remaining))
        if n == 0:
            return 0
        ctx = self.programs.ctx
        prog = _program(self.programs, "shadow_sweep.comp", medium_box=self.medium_box)
        _bind_volume(prog, self.vgpu, self.tf, self.programs, filter_mm=self.filter_mm, medium_box=self.medium_box)
        self.tex.bind_to_image(0, read=False, write=True)
        set_uniform(prog, "u_prev", 2)
        set_uniform(prog, "u_dims", self.dims)
        set_uniform(prog, "u_axis", self.axis)
        set_uniform(prog, "u_light", tuple(float(v) for v in self.light))
        set_uniform(prog, "u_step_mm", self.slice_mm)
        set_uniform(prog, "u_nsub", ray_samples(self.slice_mm, self.step_mm))
        try:
            for i in range(self.swept, self.swept + n):
                self._sampler.texture = self._slices[i % 2]
                self._sampler.use(2)
                self._slices[(i + 1) % 2].bind_to_image(1, read=False, write=True)
                set_uniform(prog, "u_slice", self.order[i])
                set_uniform(prog, "u_first_slice", i == 0)
                prog.run(-(-self.items // 64), 1, 1)
                ctx.memory_barrier()
        finally:
            self._sampler.clear(2)  # later passes sample unit 2 with their textures' own settings
        self.swept += n
        return n

    def release(self) -> None:
        for t in self._slices:
            t.release()
        self._slices = []
        if self._sampler is not None:
            self._sampler.release()
            self._sampler = None


def shadow_sweep(programs: ProgramCache, vgpu, tf, grid: Layout, shadow_tex, light: np.ndarray,
                 step_mm: float, filter_mm: float | None = None, medium_box=None) -> None:
    """The whole shadow volume by a slice sweep (ShadowSweep) in one go."""
    sweep = ShadowSweep(programs, vgpu, tf, grid, shadow_tex, light, step_mm, filter_mm, medium_box)
    try:
        sweep.run()
    finally:
        sweep.release()


def shadow_brute(programs: ProgramCache, vgpu, tf, grid: Layout, shadow_tex, light: np.ndarray,
                 step_mm: float, filter_mm: float | None = None, medium_box=None) -> None:
    prog = _program(programs, "shadow_brute.comp", medium_box=medium_box)
    _bind_volume(prog, vgpu, tf, programs, filter_mm=filter_mm, medium_box=medium_box)
    shadow_tex.bind_to_image(0, read=False, write=True)
    set_uniform(prog, "u_light", tuple(float(v) for v in light))
    set_uniform(prog, "u_step_mm", float(step_mm))
    dispatch(prog, grid)


def scatter(programs: ProgramCache, vgpu, tf, layout: Layout, out_tex, shadow_tex, dirs: np.ndarray,
            first: int, count: int, w_prev: float, w_total: float, radius_mm: float, step_mm: float,
            aprons: bool = True, filter_mm: float | None = None, surface_offset_mm: float = 0.0,
            surface_shift=None, medium_box=None) -> None:
    """Fold directions [first, first + count) into the weighted running average (each cell
    evaluated at its surface_point); w_prev is the weight already in out_tex, w_total = w_prev +
    the weights of these directions."""
    prog, made = _shifted_pass(programs, "scatter.comp", {}, vgpu, tf, layout, filter_mm, surface_offset_mm,
                               surface_shift, medium_box)
    shadow_tex.use(2)
    set_uniform(prog, "u_shadow", 2)
    out_tex.bind_to_image(0, read=True, write=True)
    set_uniform(prog, "u_radius_mm", float(radius_mm))
    set_uniform(prog, "u_nsamples", ray_samples(radius_mm, step_mm))
    weights = dirs[:, 3].astype(np.float64)
    done = float(w_prev)
    for start, n in _direction_batches(prog, dirs, first, count):
        # the last batch ends at the caller's w_total exactly
        end = float(w_total) if start + n == first + count else done + float(weights[start:start + n].sum())
        set_uniform(prog, "u_wprev", done)
        set_uniform(prog, "u_wtotal", end)
        dispatch(prog, layout)
        done = end
    for t in made:
        t.release()
    if aprons:
        fill_aprons(programs, layout, out_tex)


# Cells [0, n) whose move to the surface point is stored in a shadow grid's shift texture
# (shadow_surface), by texture: the texture is per TF (VolumeGPU.derived), filled as resamplings go.
_SHIFTS_RECORDED: "weakref.WeakKeyDictionary[moderngl.Texture3D, int]" = weakref.WeakKeyDictionary()


def shadow_surface(programs: ProgramCache, vgpu, tf, grid: Layout, shadow_tex, surface_offset_mm: float,
                   filter_mm: float | None = None, out=None, span: tuple[int, int] | None = None,
                   medium_box=None):
    """The shadow volume resampled at every cell's surface_point (shaders/shadow_surface.comp):
    into `out` (a new texture like `shadow_tex` by default; the caller releases the old one),
    only cells [first, end) of `span` if given; `shadow_tex` itself when the offset is 0.

    Each cell's move to its surface point does not depend on the light: the first resampling
    of a TF on a grid stores it (RGBA16F, 8 bytes a cell, kept with the TF's textures), later
    ones (a light change) read it instead of seven extinction values a cell."""
    if surface_offset_mm <= 0.0:
        return shadow_tex
    ctx = programs.ctx
    out = grid.texture(ctx, 1, "f2") if out is None else out
    total = grid.groups[0].interior_items if grid.kind == "dense" else None
    if total is None:
        raise ValueError("the shadow is a dense grid")
    first, end = (0, total) if span is None else (max(0, span[0]), min(total, span[1]))
    width = default_filter_mm(vgpu) if filter_mm is None else float(filter_mm)
    dims = "x".join(str(int(d)) for d in grid.dims)

    def new_shifts():
        tex = grid.texture(ctx, 4, "f2")
        tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        return tex
    if medium_box is None:
        shifts = vgpu.derived(tf.key, f"shadow_shift:{dims}:{surface_offset_mm:.6g}:{width:.6g}", new_shifts)
    else:  # the moves depend on the crop box too: recorded for this call only, not kept per box
        shifts = new_shifts()
    recorded = _SHIFTS_RECORDED.get(shifts, 0)
    for record, lo, hi in ((False, first, min(end, recorded)), (True, max(first, recorded), end)):
        if lo >= hi:
            continue
        prog = _program(programs, "shadow_surface.comp", {"SHIFT_RECORD" if record else "SURFACE_SHIFT": 1},
                        medium_box)
        _bind_volume(prog, vgpu, tf, programs, filter_mm=filter_mm, surface_offset_mm=surface_offset_mm,
                     medium_box=medium_box)
        shadow_tex.use(2)
        set_uniform(prog, "u_shadow_in", 2)
        if record:
            vgpu.tf_textures(tf).occupancy_texture.use(3)
            set_uniform(prog, "u_occupancy", 3)
            set_uniform(prog, "u_volume_size", tuple(int(n) for n in vgpu.shape))
            set_uniform(prog, "u_block", int(vgpu.skip_blocks.block))
            shifts.bind_to_image(1, read=False, write=True)
        else:
            shifts.use(SHIFT_UNIT)
            set_uniform(prog, "u_surface_shift", SHIFT_UNIT)
        out.bind_to_image(0, read=False, write=True)
        dispatch(prog, grid, span=(lo, hi))
    if medium_box is not None:
        shifts.release()
    elif first <= recorded < end:
        _SHIFTS_RECORDED[shifts] = end
    return out


def read_field(tex, components: int | None = None) -> np.ndarray:
    """Texture -> numpy (d, h, w[, c]) float32 (f2 or f4 textures)."""
    w, h, d = tex.size
    c = components or tex.components
    dt = np.float16 if tex.dtype == "f2" else np.float32
    a = np.frombuffer(tex.read(), dtype=dt).astype(np.float32).reshape(d, h, w, c)
    return a[..., 0] if c == 1 else a
