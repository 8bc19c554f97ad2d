"""The illumination one request needs (IlluminationState): the parts IlluminationCache.state()
found or built for it (gpu/illumination/cache.py), its refinement (one step of every unconverged
term, in terms.TERMS order, and the progress summed over its terms) and what the ray caster reads
of it (its defines, its bindings)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ...request import RefinementState
from .layout import Layout
from .terms import PARTS, TERMS, Part, StepBudget, Term

if TYPE_CHECKING:
    from .cache import IlluminationCache


class IlluminationState:
    """The illumination one request needs: its parts (`parts`, by name: the layout and its
    terms); refine() advances every unconverged term one step."""

    def __init__(self, cache: IlluminationCache, vgpu, tf, needs, parts: dict[str, Part]):
        self.cache = cache
        self.vgpu = vgpu
        self.tf = tf
        self.needs = needs
        self.parts = parts
        self.last_timings_ms: dict[str, float] = {}

    def __getattr__(self, name: str):
        # state._lao, state._shadow ...: a part by name (None if the state has none; tests, benchmarks)
        if name.startswith("_") and name[1:] in PARTS:
            return self.__dict__["parts"].get(name[1:])
        raise AttributeError(name)

    def terms(self) -> list[Term]:
        """Its terms in the order a step refines them (terms.TERMS)."""
        return [self.parts[t.name] for t in TERMS if t.name in self.parts]

    def term(self, name: str) -> Term | None:
        return self.parts.get(name)

    def recency_order(self) -> list[Part]:
        """Its parts, the ones others are built on last (the cache keeps those more recent)."""
        layout = self.parts.get("layout")
        return [*reversed(self.terms()), *([layout] if layout is not None else [])]

    # ------------------------------------------------------------ progress
    @property
    def refinement(self) -> RefinementState:
        step = total = 0
        for e in self.terms():
            s, t = e.refinement()
            step, total = step + s, total + t
        return RefinementState(step, total)

    @property
    def converged(self) -> bool:
        return self.refinement.converged

    def refine(self, budget_ms: float | None = None) -> RefinementState:
        """One refinement step of every unconverged term (terms.TERMS order): the shadow volume
        (once, or a budget's worth of its sweep), one batch of scattering directions, and a batch
        of LAO directions sized to what is left of `budget_ms` (timed with ctx.finish(); None:
        the cache's fixed directions per step)."""
        terms = self.terms()
        for e in terms:
            e.check()
        budget = StepBudget(budget_ms)
        timings: dict[str, float] = {}
        for e in terms:
            if not e.converged:
                e.step(self, budget, timings)
        self.cache.touch(self)
        self.last_timings_ms = timings
        return self.refinement

    def converge(self) -> RefinementState:
        while not self.converged:
            self.refine()
        return self.refinement

    # ------------------------------------------------------------ ray caster interface
    def cache_keys(self) -> tuple:
        """The keys of the cached parts this state combines (identifies its textures)."""
        return tuple(e.key for e in self.parts.values())

    def defines(self) -> dict:
        d = {}
        for e in self.parts.values():
            d.update(e.defines())
        return d

    def bind(self, program, first_unit: int) -> int:
        """Bind the textures to units first_unit.. and set illumination.glsl's uniforms; next free unit."""
        for e in self.terms():
            e.check()
        unit = first_unit
        for e in self.parts.values():
            unit = e.bind(program, unit, self)
        return unit

    @property
    def surface_offset_mm(self) -> float:
        """How far outside its surface a point's light is evaluated (IlluminationConfig
        surface_offset_voxels; the reference renders' exact shadows follow it)."""
        terms = self.terms()
        return float(terms[0].key.surface_offset_mm) if terms else 0.0

    # ------------------------------------------------------------ introspection (tests, benchmarks)
    @property
    def layout(self) -> Layout | None:
        part = self.parts.get("layout")
        return part.layout if part is not None else None

    @property
    def lao_texture(self):
        return self._lao.tex if self._lao else None

    @property
    def shadow_texture(self):
        """The shadow texture frames read now (the quick grid's while the full one is swept)."""
        sh = self._shadow
        return sh.lookup_texture()[0] if sh and sh.lookup_texture() else None

    @property
    def scatter_texture(self):
        return self._scatter.tex if self._scatter else None

    def components(self) -> dict:
        """Per-term progress and timings."""
        return {e.name: e.info() for e in self.parts.values() if isinstance(e, Term)}
