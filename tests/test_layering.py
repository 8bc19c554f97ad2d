"""The layout, enforced.

The tree as it is is the one `voxlight` package (voxlight/gpu, voxlight/service and voxlight/shaders
are links to the top-level gpu/, service/ and shaders/), so Python, setuptools and import-linter see
one layout: import-linter's contracts in pyproject.toml (the core imports neither gpu nor service;
gpu never imports service; service touches gpu only through the renderer factory; the request
model imports none of its front ends) are checked on the checkout itself, and a checkout imports
its own modules, never another clone's (tests/conftest.py stops a run that would)."""

from __future__ import annotations

import os
import pkgutil
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG = tomllib.loads((ROOT / "pyproject.toml").read_text())
CONTRACTS = CONFIG["tool"]["importlinter"]["contracts"]
LINKED = ("gpu", "service", "shaders")  # voxlight/<name> -> ../<name>


def test_import_contracts_hold_on_the_checkout():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}  # this tree, whatever the environment has installed
    proc = subprocess.run([str(Path(sys.executable).with_name("lint-imports")), "--no-cache",
                           "--config", str(ROOT / "pyproject.toml")], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert f"{len(CONTRACTS)} kept, 0 broken" in out, out


def test_the_subpackages_are_links_to_the_top_level_folders():
    for name in LINKED:
        link = ROOT / "voxlight" / name
        assert link.is_symlink() and os.readlink(link) == f"../{name}", link


def test_a_checkout_imports_only_its_own_tree(tmp_path):
    """A second clone run with this environment's Python imports all of voxlight from itself: with the
    old `package-dir` mapping, voxlight came from the clone and voxlight.gpu, voxlight.service from
    the tree the environment was installed from."""
    clone = tmp_path / "clone"
    for name in ("voxlight", *LINKED):
        shutil.copytree(ROOT / name, clone / name, symlinks=True,
                        ignore=shutil.ignore_patterns("__pycache__", "static", "*.comp", "*.glsl", "*.json"))
    probe = ("import importlib.util as u\n"
             "for m in ('voxlight', 'voxlight.gpu', 'voxlight.gpu.illumination', 'voxlight.service',\n"
             "          'voxlight.service.dicomweb', 'voxlight.service.routes', 'voxlight.shaders'):\n"
             "    print(m, u.find_spec(m).origin)\n")
    out = subprocess.run([sys.executable, "-c", probe], cwd=clone, capture_output=True, text=True, timeout=60,
                         env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    assert out.returncode == 0, out.stderr
    origins = dict(line.split(" ", 1) for line in out.stdout.splitlines())
    assert len(origins) == 7, out.stdout
    elsewhere = {m: o for m, o in origins.items() if not Path(o).resolve().is_relative_to(clone.resolve())}
    assert not elsewhere, elsewhere


def test_the_core_contract_names_every_core_module():
    import voxlight

    core = set(next(c for c in CONTRACTS if c["id"] == "core")["source_modules"])
    modules = {f"voxlight.{m.name}" for m in pkgutil.iter_modules(voxlight.__path__)}
    composition = {"voxlight.cli"}  # the entry point wires core, gpu and service together
    assert modules - {f"voxlight.{name}" for name in LINKED} - composition == core
