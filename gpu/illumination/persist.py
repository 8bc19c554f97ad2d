"""Converged illumination parts read out of the GPU and installed back (voxlight/illumination_store.py
keeps them on disk).

What it needs of a term (gpu/illumination/terms.py `Term`): `textures()` (the
GPU textures frames read, by name), `fresh`, `converged`, `mark_converged()`,
and the gains the renderer measured on it (`gains`, `gains_converged`,
`set_gains()`), stored with it so a restored term needs no probe frames.  The cache calls
`restore()` on the parts of a state it has just made (before any of them is
computed: a stored part costs one file read and one texture upload), the
renderer calls `save()` from idle time once a state has converged.
"""

from __future__ import annotations

import logging
import weakref

import numpy as np

from ...illumination_store import IlluminationStore, stable_key, volume_fingerprint

log = logging.getLogger("voxlight.gpu.illumination.persist")



def _stored_kind(part) -> bool:
    """A term is stored; a layout is rebuilt (it costs little)."""
    return part is not None and hasattr(part, "textures")


def _describe(tex) -> list:
    return [list(tex.size), tex.components, tex.dtype]


class StatePersistence:
    """Stored illumination for one illumination cache (one render thread)."""

    def __init__(self, store: IlluminationStore) -> None:
        self.store = store
        self._volumes: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # VolumeGPU -> [key, fingerprint]
        self._tried: weakref.WeakSet = weakref.WeakSet()  # parts looked up already
        self._saved: weakref.WeakSet = weakref.WeakSet()  # parts written (or found) already
        self.restored = 0

    def name_volume(self, vgpu, key: str) -> None:
        """`vgpu` is the renderer's volume `key` (its folder in the store)."""
        self._volumes[vgpu] = [key, None]

    def _where(self, vgpu, entry):
        known = self._volumes.get(vgpu)
        if known is None:
            return None
        if known[1] is None:
            known[1] = volume_fingerprint(vgpu.volume)
        text = repr(stable_key(entry.key, known[1]))
        return self.store.path(known[0], text), text

    def restore(self, vgpu, entries) -> None:
        """Install the stored texels of every part in `entries` that nothing has been computed
        for yet; a part without a usable file is left to be computed."""
        for entry in entries:
            if not _stored_kind(entry) or entry in self._tried or not entry.fresh:
                continue
            self._tried.add(entry)
            where = self._where(vgpu, entry)
            if where is None:
                continue
            path, text = where
            textures = entry.textures()
            stored = self.store.load(path, {"key": text, "textures": {n: _describe(t) for n, t in textures.items()}})
            if stored is None:
                continue
            try:
                for name, tex in textures.items():
                    tex.write(stored.arrays[name].tobytes())
            except Exception as exc:  # noqa: BLE001 - a file that passed its header but not its size
                log.warning("stored illumination %s ignored: %s", path.name, type(exc).__name__)
                continue
            entry.mark_converged()
            if stored.meta.get("gains") is not None:
                entry.set_gains({m: float(g) for m, g in stored.meta["gains"].items()})
            self._saved.add(entry)
            self.restored += 1

    def pending(self, state) -> bool:
        """Whether `state` has converged parts not yet stored."""
        return any(e.converged and e not in self._saved for e in self._terms(state))

    def save(self, state) -> bool:
        """Hand the converged parts of `state` not yet stored to the store's writer (the texels
        are read here, on the render thread); False when there was none."""
        wrote = False
        for entry in self._terms(state):
            if not entry.converged or entry in self._saved:
                continue
            self._saved.add(entry)
            where = self._where(state.vgpu, entry)
            if where is None:
                continue
            path, text = where
            textures = entry.textures()
            # the texel bits as unsigned integers of their size: exact, whatever the format
            arrays = {n: np.frombuffer(t.read(), f"u{t.dtype[-1]}") for n, t in textures.items()}
            meta = {"key": text, "kind": entry.kind, "textures": {n: _describe(t) for n, t in textures.items()}}
            if getattr(entry, "gains_converged", False):
                meta["gains"] = dict(entry.gains)
            wrote = self.store.save(path, meta, arrays) or wrote
        return wrote

    @staticmethod
    def _terms(state):
        return [e for e in state.terms() if _stored_kind(e)]

    def stats(self) -> dict:
        return {"restored": self.restored, **self.store.stats()}
