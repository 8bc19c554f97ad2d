"""Converged illumination parts read out of the GPU and installed back (voxlight/illumination_store.py
keeps them on disk).

What it needs of a term (gpu/illumination/terms.py `Term`): `textures()` (the
GPU textures frames read, by name), `fresh`, `converged`, `mark_converged()`,
and the gains the renderer measured on it (`gains`, `gains_converged`,
`set_gains()`), stored with it so a restored term needs no probe frames.  A
converged state's pre-lit volume (combine.py) and the matched exposure the
renderer measured for its mode are stored too (baking the one and probing the
other cost a restarted replica's first frame of the CT head 1.3 s and 0.5 s).

The cache calls `restore()` on the parts of a state it has just made (before
any of them is computed: a stored part costs one file read and one texture
upload), combine.py `restore_prelit()` before it would bake, and the renderer
`save()` from idle time once a state has converged.
"""

from __future__ import annotations

import logging
import weakref

import numpy as np

from ...illumination_store import IlluminationStore, stable_key, volume_fingerprint

log = logging.getLogger("voxlight.gpu.illumination.persist")


def _stable(key, token: str):
    """A key (a cache key, a BakedKey, or a tuple of them and plain values) as a restarted process
    names it too (voxlight.illumination_store.stable_key)."""
    if isinstance(key, tuple):
        return tuple(_stable(k, token) for k in key)
    return stable_key(key, token) if hasattr(key, "__dataclass_fields__") else key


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
        self._prelit: list = []  # (state, baked key, texture, light scale) baked, to be written from idle time
        self.restored = 0

    def name_volume(self, vgpu, key: str) -> None:
        """`vgpu` is the renderer's volume `key` (its folder in the store)."""
        self._volumes[vgpu] = [key, None]

    def _where(self, vgpu, key):
        known = self._volumes.get(vgpu)
        if known is None:
            return None
        if known[1] is None:
            known[1] = volume_fingerprint(vgpu.volume)
        text = repr(_stable(key, known[1]))
        return self.store.path(known[0], text), text

    def restore(self, vgpu, entries) -> None:
        """Install the stored texels of every part in `entries` that nothing has been computed
        for yet; a part without a usable file is left to be computed."""
        for entry in entries:
            if not _stored_kind(entry) or entry in self._tried or not entry.fresh:
                continue
            self._tried.add(entry)
            where = self._where(vgpu, entry.key)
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
        """Whether `state` has converged parts (or a pre-lit volume) not yet stored."""
        return any(e.converged and e not in self._saved for e in self._terms(state)) or \
            any(p[0] is state for p in self._prelit)

    # --- the pre-lit volume (gpu/illumination/combine.py): baked from the terms, stored beside them
    def prelit_baked(self, state, key, tex, scale: float) -> None:
        """A pre-lit volume was baked: it is written with the state's next idle `save()`."""
        self._prelit = [p for p in self._prelit if p[2] is not tex][-3:] + [(state, key, tex, scale)]

    def restore_prelit(self, state, key, make_texture):
        """(texture, light scale) of the stored pre-lit volume `key` of `state`, else None;
        `make_texture()` makes the empty texture it is installed in."""
        where = self._where(state.vgpu, key)
        if where is None:
            return None
        path, text = where
        tex = make_texture()
        stored = self.store.load(path, {"key": text, "textures": {"light": _describe(tex)}})
        try:
            if stored is None:
                raise LookupError
            tex.write(stored.arrays["light"].tobytes())
        except Exception:  # noqa: BLE001 - none, or a file that passed its header but not its size
            tex.release()
            return None
        self.restored += 1
        return tex, float(stored.meta["scale"])

    # --- a gain the renderer measured on a converged state (the matched exposure of a mode)
    def load_gain(self, state, name: tuple) -> float | None:
        where = self._where(state.vgpu, ("gain", name, state.cache_keys()))
        if where is None:
            return None
        stored = self.store.load(where[0], {"key": where[1], "kind": "gain"})
        return float(stored.meta["gain"]) if stored is not None else None

    def save_gain(self, state, name: tuple, gain: float) -> None:
        where = self._where(state.vgpu, ("gain", name, state.cache_keys()))
        if where is not None:
            self.store.save(where[0], {"key": where[1], "kind": "gain", "gain": float(gain)}, {})

    def _save_prelit(self, state) -> bool:
        wrote = False
        for item in [p for p in self._prelit if p[0] is state]:
            self._prelit.remove(item)
            _, key, tex, scale = item
            where = self._where(state.vgpu, key)
            if where is None:
                continue
            try:
                texels = np.frombuffer(tex.read(), f"u{tex.dtype[-1]}")
            except Exception:  # noqa: BLE001 - released meanwhile (the memory budget): nothing to store
                continue
            path, text = where
            meta = {"key": text, "kind": "prelit", "scale": scale, "textures": {"light": _describe(tex)}}
            wrote = self.store.save(path, meta, {"light": texels}) or wrote
        return wrote

    def save(self, state) -> bool:
        """Hand the converged parts of `state` not yet stored to the store's writer (the texels
        are read here, on the render thread); False when there was none."""
        wrote = False
        for entry in self._terms(state):
            if not entry.converged or entry in self._saved:
                continue
            self._saved.add(entry)
            where = self._where(state.vgpu, entry.key)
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
        return self._save_prelit(state) or wrote

    @staticmethod
    def _terms(state):
        return [e for e in state.terms() if _stored_kind(e)]

    def stats(self) -> dict:
        return {"restored": self.restored, **self.store.stats()}
