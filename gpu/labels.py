"""A segmentation on the GPU: what the ray caster's LABELS variant reads, and the classification
that makes the labels take part in everything else.

A frame with a segmentation (RenderRequest.labels) is rendered with `LabelledTF` in place of its
transfer function.  It is the volume's TF (its opacity 0 with `show_volume` off) and the labels
as one medium: its skip blocks, occupied box and framing include the visible labels' blocks, so
the ray caster does not leap over an organ the CT's TF leaves empty, and its illumination (the
same cache, keyed by its own key) stores light there and sees the label matter: the
pre-classified extinction the LAO, shadow and scattering passes integrate (passes.sigma_volume)
gets each visible label's, `add_extinction`.

The ray caster (shaders/raycast.comp, LABELS) reads three textures of `LabelGPU`:
- `u_label_field` (R8, linear): the visible labels' smoothed mask (voxlight/segmentation.py
  coverage_field); its 0.5 level is the surface, its gradient the surface's normal;
- `u_label_ids` (R8UI, nearest): the label index a sample is coloured by (segmentation.colour_ids);
- `u_label_style` (256 x 1 RGBA32F): per index rgb and opacity (0: hidden).
A segment of the ray adds the label's colour with opacity 1 - (1 - opacity)^|coverage change|: a
surface crossed has that opacity however the samples fall (an opaque organ is opaque, a 0.5 one
lets half through at each of its two surfaces), shaded like the CT's surfaces (the gradient of the
field as normal, the mode's light at the point).

Label extinction for the illumination: opacity per crossing as extinction, -ln(1 - opacity) times
|grad coverage| (per mm), so the optical depth through a surface is about -ln(1 - opacity).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import moderngl
import numpy as np

from ..segmentation import (LabelView, colour_ids, coverage_field, index_map, label_index, label_values,
                            occupied_box, style_table)
from .blocks import _block_reduce
from .context import release_values

MAX_OPACITY = 0.999  # an opaque surface's extinction stays finite
FIELDS_KEPT = 2  # visible sets whose textures are kept (the viewer toggles one label at a time)


def _nearest(data: np.ndarray, shape_xyz) -> np.ndarray:
    """A label map brought to another grid of the same box by nearest voxel (a large volume's
    coarse first level)."""
    nx, ny, nz = shape_xyz
    if data.shape == (nz, ny, nx):
        return data
    idx = [np.minimum(((np.arange(n) + 0.5) * data.shape[a] / n).astype(np.int64), data.shape[a] - 1)
           for a, n in enumerate((nz, ny, nx))]
    return data[np.ix_(*idx)]


@dataclass
class _Visible:
    field: np.ndarray  # uint8 coverage (z, y, x)
    ids: np.ndarray  # uint8 colour index (z, y, x)
    box: tuple | None  # the box of the field's non-zero voxels, grown by one (segmentation.occupied_box)
    field_tex: moderngl.Texture3D
    ids_tex: moderngl.Texture3D
    occupied: dict  # block size -> bool (bz, by, bx) of blocks the field reaches


class LabelGPU:
    """One segmentation's label map for one volume grid; textures per visible set."""

    def __init__(self, ctx: moderngl.Context, data: np.ndarray, shape_xyz, spacing, colours: dict | None = None):
        self.ctx = ctx
        self.values, _ = label_values(data)
        self.index = label_index(self.values)
        self.ids = index_map(_nearest(np.asarray(data), shape_xyz), self.index)
        self.shape = tuple(int(n) for n in shape_xyz)
        self.spacing = np.asarray(spacing, np.float64)
        self.colours = colours or {}
        self._visible: dict[bytes, _Visible] = {}
        self._styles: dict[str, moderngl.Texture] = {}

    # --- per request ---------------------------------------------------
    def table(self, view: LabelView) -> np.ndarray:
        return style_table(self.values, view.styles, {v: {"color": c} for v, c in self.colours.items()})

    def visible(self, view: LabelView) -> _Visible:
        shown = self.table(view)[:, 3] > 0.0
        key = shown.tobytes()
        entry = self._visible.pop(key, None)
        if entry is None:
            field = coverage_field(self.ids, shown)
            ids = colour_ids(self.ids, shown)
            field_tex = self.ctx.texture3d(self.shape, 1, np.ascontiguousarray(field), dtype="f1")
            field_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            ids_tex = self.ctx.texture3d(self.shape, 1, np.ascontiguousarray(ids), dtype="u1")
            ids_tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
            for tex in (field_tex, ids_tex):
                tex.repeat_x = tex.repeat_y = tex.repeat_z = False
            entry = _Visible(field, ids, occupied_box(field > 0, 1), field_tex, ids_tex, {})
            while len(self._visible) >= FIELDS_KEPT:
                self._release(self._visible.pop(next(iter(self._visible))))
        self._visible[key] = entry  # most recently used last
        return entry

    def occupied(self, view: LabelView, block: int) -> np.ndarray:
        """bool (bz, by, bx): the blocks of `block` voxels (with their one-voxel apron, as the
        block tables) where the visible labels' field is not 0."""
        entry = self.visible(view)
        if block not in entry.occupied:
            occupied = np.zeros(tuple(-(-n // block) for n in entry.field.shape), bool)
            if entry.box is not None:  # the blocks about the box (zero beyond it: so are the aprons there)
                lo = [b.start // block * block for b in entry.box]
                hi = [min(n, -(-b.stop // block) * block) for b, n in zip(entry.box, entry.field.shape)]
                sub = entry.field[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] > 0
                reduced = _block_reduce(sub.view(np.uint8), block, np.max, np.maximum) > 0
                at = [v // block for v in lo]
                occupied[at[0]:at[0] + reduced.shape[0], at[1]:at[1] + reduced.shape[1],
                         at[2]:at[2] + reduced.shape[2]] = reduced
            entry.occupied[block] = occupied
        return entry.occupied[block]

    def extinction(self, view: LabelView):
        """(box, float32 extinction per mm in it): the visible labels' (module docstring) in the box of
        their field (None: no label visible)."""
        entry = self.visible(view)
        box = entry.box
        if box is None or any(b.stop - b.start < 2 for b in box):
            return None
        field = entry.field[box].astype(np.float32) / 255.0
        grad = np.gradient(field, *self.spacing[::-1])
        magnitude = np.sqrt(sum(g * g for g in grad))
        opacity = np.minimum(self.table(view)[:, 3], MAX_OPACITY)
        return box, (-np.log1p(-opacity[entry.ids[box]]) * magnitude).astype(np.float32)

    def bind(self, prog, view: LabelView, unit: int) -> int:
        """Bind the textures to units unit.. and set labels.glsl's samplers; the next free unit."""
        entry = self.visible(view)
        table = self.table(view)
        style_key = hashlib.sha1(table.tobytes()).hexdigest()
        style = self._styles.get(style_key)
        if style is None:
            release_values(self._styles)  # one table kept: the latest frame's
            style = self.ctx.texture((table.shape[0], 1), 4, table.tobytes(), dtype="f4")
            style.filter = (moderngl.NEAREST, moderngl.NEAREST)
            self._styles[style_key] = style
        for i, (name, tex) in enumerate((("u_label_field", entry.field_tex), ("u_label_ids", entry.ids_tex),
                                         ("u_label_style", style))):
            tex.use(unit + i)
            if name in prog:
                prog[name].value = unit + i
        return unit + 3

    # --- bookkeeping ---------------------------------------------------
    @property
    def nbytes(self) -> int:
        voxels = int(np.prod(self.shape))
        return len(self._visible) * 2 * voxels + len(self._styles) * 256 * 16

    @staticmethod
    def _release(entry: _Visible) -> None:
        entry.field_tex.release()
        entry.ids_tex.release()

    def release(self) -> None:
        for entry in self._visible.values():
            self._release(entry)
        self._visible.clear()
        release_values(self._styles)


class LabelledTF:
    """The volume's TF and a segmentation as one classification (module docstring): what a frame
    with labels is rendered with in place of `tf`.  The tables are the TF's (with zero opacity
    when `view.show_volume` is off); `occupied_blocks`, which the block tables ask
    (gpu/blocks.py BlockTable.occupancy), names the visible labels' blocks; `add_extinction` adds
    the labels' extinction to the pre-classified volume.  Anything else is the TF's."""

    def __init__(self, tf, labels: LabelGPU, view: LabelView, labels_id: str):
        self.tf, self.labels, self.view = tf, labels, view
        # Keyed by the labels' opacities (0: hidden), not their colours: the tables, the skip blocks and
        # the illumination are the same for any colour, so a recoloured label keeps the converged light
        # (the frame's colours are the request's, in its view key: gpu/accumulate.py view_key).
        digest = hashlib.sha1(np.ascontiguousarray(labels.table(view)[:, 3]).tobytes()).hexdigest()[:16]
        self.key = f"{tf.key}|labels:{labels_id}:{digest}:{int(view.show_volume)}"

    def __getattr__(self, name):
        return getattr(self.tf, name)

    def lookup_table(self, vmin, vmax, n=1024):
        table = np.array(self.tf.lookup_table(vmin, vmax, n))
        if not self.view.show_volume:
            table[:, 3] = 0.0
        return table

    def preintegration_table(self, vmin, vmax, n=256):
        table = self.tf.preintegration_table(vmin, vmax, n)
        return table if self.view.show_volume else np.zeros_like(table)

    def cumulative_extinction_table(self, vmin, vmax, n=4096):
        table = self.tf.cumulative_extinction_table(vmin, vmax, n)
        return table if self.view.show_volume else np.zeros_like(table)

    def max_alpha_in(self, lo, hi, pad: float = 0.0):
        return self.tf.max_alpha_in(lo, hi, pad=pad) if self.view.show_volume else np.zeros(np.shape(lo))

    def occupied_blocks(self, block: int) -> np.ndarray:
        """The blocks of `block` voxels the visible labels occupy, besides those the TF's values do
        (gpu/blocks.py BlockTable.occupancy asks: the skip, leap and illumination blocks)."""
        return self.labels.occupied(self.view, block)

    def bind_labels(self, prog, unit: int) -> int:
        """The ray caster's label textures (LABELS), from texture unit `unit`; the next free one."""
        return self.labels.bind(prog, self.view, unit)

    def add_extinction(self, sigma_tex) -> None:
        """Add the visible labels' extinction to the pre-classified R16F volume (passes.sigma_volume)."""
        found = self.labels.extinction(self.view)
        if found is None:
            return
        (zs, ys, xs), labels = found
        sigma_tex.ctx.memory_barrier()  # the classification's image stores first
        sigma = np.frombuffer(sigma_tex.read(), np.float16).reshape(self.labels.ids.shape)[zs, ys, xs]
        total = np.minimum(sigma.astype(np.float32) + labels, 6e4).astype(np.float16)
        sigma_tex.write(np.ascontiguousarray(total), viewport=(xs.start, ys.start, zs.start, xs.stop - xs.start,
                                                               ys.stop - ys.start, zs.stop - zs.start))

    def __eq__(self, other) -> bool:
        return isinstance(other, LabelledTF) and other.key == self.key

    def __hash__(self) -> int:
        return hash(self.key)
