"""Layering, enforced: import-linter's contracts in pyproject.toml (the core imports
neither gpu nor service; gpu never imports service; service touches gpu only
through the renderer factory) hold for the package as it is installed."""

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
LAYOUT = CONFIG["tool"]["setuptools"]["package-dir"]  # voxlight.gpu -> gpu, ...


def installed_tree(dest: Path) -> Path:
    """The package laid out as it is installed (voxlight/gpu/... from gpu/ ...): import-linter
    follows the file tree of its root package and cannot see the editable install's mapping."""
    for package, folder in sorted(LAYOUT.items(), key=lambda kv: kv[0].count(".")):
        target = dest.joinpath(*package.split("."))
        shutil.copytree(ROOT / folder, target, dirs_exist_ok=True,
                        ignore=lambda d, names: [n for n in names if not (n.endswith(".py") or
                                                                          (Path(d) / n).is_dir())])
    return dest


def test_import_contracts_hold(tmp_path):
    tree = installed_tree(tmp_path / "src")
    env = {**os.environ, "PYTHONPATH": str(tree)}
    proc = subprocess.run([str(Path(sys.executable).with_name("lint-imports")), "--no-cache",
                           str(ROOT / "pyproject.toml")], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=300)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert f"{len(CONFIG['tool']['importlinter']['contracts'])} kept, 0 broken" in out, out


def test_the_core_contract_names_every_core_module():
    import voxlight

    core = set(next(c for c in CONFIG["tool"]["importlinter"]["contracts"] if c["id"] == "core")["source_modules"])
    modules = {f"voxlight.{m.name}" for m in pkgutil.iter_modules(voxlight.__path__)}
    composition = {"voxlight.cli"}  # the entry point wires core, gpu and service together
    assert modules - {"voxlight.gpu", "voxlight.service", "voxlight.shaders"} - composition == core
