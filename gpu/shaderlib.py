"""GLSL loading: `#include "x.glsl"` resolution with `#line` markers, variant
`#define`s, and a per-context program cache.

Each source file gets a numeric id in `#line N id`; `ShaderError` maps ids back
to file names so a compile error points at the right file and line.
"""

from __future__ import annotations

import re
from importlib import resources
from pathlib import Path

import moderngl
import numpy as np

from .. import renderer as renderer_faults

from ..modes import shader_constants

GLSL_VERSION = "#version 430 core"
# Sizes every shader may rely on at compile time (voxlight.gpu.volume_gpu's tables).
COMMON_DEFINES = {"TF_TABLE_SIZE": 1024, "PREINT_SIZE": 256, "CUMULATIVE_SIZE": 4096}
# The shading modes' MODE_<NAME> constants, from the table in voxlight/modes.py.
MODE_DEFINES = shader_constants()
_INCLUDE = re.compile(r'^\s*#include\s+"([^"]+)"\s*$')
# `uniform <type> name[N], other;` (layout and memory qualifiers before `uniform` are fine)
_UNIFORM = re.compile(r"\buniform\s+\w+\s+([^;{]+);")


class ShaderError(renderer_faults.ShaderError):
    """A program that does not compile or link, or a uniform its source does not declare."""


def shader_dir() -> Path:
    return Path(str(resources.files("voxlight.shaders")))


def _read(name: str) -> str:
    path = shader_dir() / name
    if not path.is_file():
        raise ShaderError(f"shader source {name!r} not found in {shader_dir()}")
    return path.read_text()


def _matching(name: str) -> list[str]:
    """`name`, or with a `*` the files it matches in name order (`#include "include/terms/*.glsl"`:
    every illumination term's lookup, so a new term's file needs no line elsewhere)."""
    if "*" not in name:
        return [name]
    return sorted(p.relative_to(shader_dir()).as_posix() for p in shader_dir().glob(name) if p.is_file())


def preprocess(name: str, defines: dict | None = None) -> tuple[str, list[str]]:
    """Return (full source, file table).  Each include is pasted once."""
    files: list[str] = []
    seen: set[str] = set()

    def expand(fname: str) -> list[str]:
        if fname in seen:
            return []
        seen.add(fname)
        files.append(fname)
        fid = len(files) - 1
        out = [f"// --- start of \"{fname}\" ---", f"#line 1 {fid}"]
        for lineno, line in enumerate(_read(fname).splitlines(), start=1):
            m = _INCLUDE.match(line)
            if m:
                inc = m.group(1) if "/" in m.group(1) else f"include/{m.group(1)}"
                for one in _matching(inc):
                    out.extend(expand(one))
                out.append(f"#line {lineno + 1} {fid}")
            else:
                out.append(line)
        out.append(f"// --- end of \"{fname}\" ---")
        return out

    header = [GLSL_VERSION]
    for key, value in sorted({**COMMON_DEFINES, **MODE_DEFINES, **(defines or {})}.items()):
        header.append(f"#define {key} {int(value) if isinstance(value, bool) else value}")
    body = expand(name)
    return "\n".join(header + body) + "\n", files


def _explain(exc: Exception, files: list[str]) -> ShaderError:
    text = str(exc)
    # Mesa and NVIDIA print "0:12(3)" / "0(12)"; replace the file id with its name.
    def sub(m):
        fid = int(m.group(1))
        fname = files[fid] if fid < len(files) else f"<{fid}>"
        return f"{fname}:{m.group(2)}"
    return ShaderError(re.sub(r"\b(\d+)[:(](\d+)\)?", sub, text))


def declared_uniforms(source: str) -> frozenset[str]:
    """The uniform names a program's source declares (in any #if branch)."""
    names = set()
    for decl in _UNIFORM.findall(re.sub(r"//[^\n]*", "", source)):
        for part in decl.split(","):
            names.add(part.split("[")[0].split("=")[0].strip())
    return frozenset(n for n in names if n)


def set_uniform(program, name: str, value) -> None:
    """Set a uniform of a ProgramCache program.  One its source declares but the compiler
    optimised away (unused in this variant) is skipped; a name the source does not declare
    at all is a bug and raises ShaderError (GPU errors are loud)."""
    try:
        member = program[name]
    except KeyError:
        declared = (program.extra or {}).get("uniforms", frozenset())
        if name not in declared:
            raise ShaderError(f"the program ({(program.extra or {}).get('name', '?')}) declares no uniform "
                              f"{name!r}") from None
        return
    member.value = value


MAX_WORK_GROUPS = 65535  # per dispatch axis: OpenGL 4.3's guaranteed minimum


def run_on_blocks(programs: "ProgramCache", name: str, mask, block: int, bind, defines: dict | None = None,
                  run_z: int = 1, run_y: int = 1) -> None:
    """Run the compute shader `name` on the blocks set in `mask` (bool (z, y, x), `block` voxels
    an edge): the blocks' (x, y, z) voxel origins go to storage buffer 0, one column of work groups
    of 8 x 8/run_y x 1 (BLOCK, LX, LY, LZ, RUN_Z defined) covers a block, each invocation `run_y`
    voxels along y and `run_z` along z, `u_first_block` says which block the dispatch starts at.  `bind(prog)` binds the shader's own
    textures, images and uniforms; `defines`: the shader's own variant."""
    origins = np.zeros((int(mask.sum()), 4), np.int32)
    origins[:, :3] = np.argwhere(mask)[:, ::-1] * block
    if not len(origins):
        return
    lx = min(8, block)
    ly = lx // run_y
    prog = programs.compute(name, {**(defines or {}), "BLOCK": block, "LX": lx, "LY": ly, "LZ": 1, "RUN_Z": run_z})
    buf = programs.ctx.buffer(origins.tobytes())
    try:
        bind(prog)
        buf.bind_to_storage_buffer(0)
        groups_z = block // run_z  # per block
        per_dispatch = MAX_WORK_GROUPS // groups_z
        for first in range(0, len(origins), per_dispatch):
            set_uniform(prog, "u_first_block", first)
            prog.run(block // lx, block // (ly * run_y), groups_z * min(per_dispatch, len(origins) - first))
        programs.ctx.memory_barrier()
    finally:
        buf.release()


class ProgramCache:
    """Compiled programs per context, keyed by (sources, defines)."""

    def __init__(self, ctx: moderngl.Context):
        self.ctx = ctx
        self._programs: dict[tuple, object] = {}

    def compute(self, name: str, defines: dict | None = None) -> moderngl.ComputeShader:
        key = ("compute", name, tuple(sorted((defines or {}).items())))
        prog = self._programs.get(key)
        if prog is None:
            src, files = preprocess(name, defines)
            try:
                prog = self.ctx.compute_shader(src)
            except Exception as exc:
                raise _explain(exc, files) from exc
            prog.extra = {"name": name, "uniforms": declared_uniforms(src)}
            self._programs[key] = prog
        return prog

    def release(self) -> None:
        for prog in self._programs.values():
            prog.release()
        self._programs.clear()
