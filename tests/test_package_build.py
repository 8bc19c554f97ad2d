"""What the container image build does, without a container engine (deploy/Dockerfile): it COPYs
the package's folders into /opt/voxlight/src, `pip install .` builds a wheel there, and the
sources are removed.  voxlight/gpu, voxlight/service and voxlight/shaders are links to the top
level (pyproject.toml), and a COPY of a folder copies the links in it as links, not what they
point to: the image works only if the Dockerfile also copies what they point to, and if the wheel
holds real files for every file of the package (a shader folder that pyproject.toml does not name
is left out of the wheel, and its shaders then fail in the image only).

You should see: every link of the copied tree resolves inside the copy; the wheel built from it
holds exactly the package's files (those git tracks or would add), as files (no links), byte for byte; and the
shaders preprocess from the unpacked wheel with the same includes as from the checkout."""

from __future__ import annotations

import os
import shlex
import shutil
import stat
import subprocess
import sys
import textwrap
import zipfile
from fnmatch import fnmatch
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = ROOT / "deploy" / "Dockerfile"
DOCKERIGNORE = ROOT / ".dockerignore"
WORKDIR = "/opt/voxlight/src"


def copied_sources() -> list[tuple[str, str]]:
    """(source, destination relative to WORKDIR) of the Dockerfile's COPY lines into the build's
    source folder (those before it runs pip)."""
    out, workdir = [], None
    lines = [line for line in DOCKERFILE.read_text().splitlines() if not line.lstrip().startswith("#")]
    for line in "\n".join(lines).replace("\\\n", " ").splitlines():  # continued lines joined
        words = line.split()
        if not words:
            continue
        if words[0] == "COPY":
            words = shlex.split(line)
        if words[0] == "WORKDIR":
            workdir = words[1]
        elif words[0] == "RUN" and "pip install" in line and workdir == WORKDIR:
            break
        elif words[0] == "COPY" and workdir == WORKDIR:
            *sources, dest = [w for w in words[1:] if not w.startswith("--")]
            for src in sources:
                out.append((src, src if dest.endswith("/") and dest.strip("./") == "" else dest))
    return out


def ignored_patterns() -> list[str]:
    return [line.strip() for line in DOCKERIGNORE.read_text().splitlines()
            if line.strip() and not line.startswith("#")]


def left_out_of_the_context(path: str, patterns: list[str]) -> bool:
    """Whether .dockerignore keeps `path` (relative to the context, or a folder above it) out of the
    build context (its patterns as this repository writes them: names, paths and **/name)."""
    parts = path.split("/")
    prefixes = ["/".join(parts[:i]) for i in range(1, len(parts) + 1)]
    for pattern in patterns:
        if pattern.startswith("**/"):
            if any(fnmatch(part, pattern[3:]) for part in parts):
                return True
        elif any(fnmatch(prefix, pattern) for prefix in prefixes):
            return True
    return False


def copy_as_the_image_build_does(dest: Path) -> None:
    """COPY's rules on the build context (.dockerignore applied): a folder's contents with its links
    as links; a file (or a link named as the source) by its content."""
    patterns = ignored_patterns()

    def ignore(folder: str, names: list[str]) -> set[str]:
        rel = Path(folder).resolve().relative_to(ROOT) if Path(folder).resolve() != ROOT else Path()
        return {n for n in names if left_out_of_the_context((rel / n).as_posix(), patterns)}

    for src, to in copied_sources():
        target = dest / to
        assert not left_out_of_the_context(src, patterns), f"the Dockerfile COPYs {src}, which .dockerignore leaves out"
        if (ROOT / src).is_dir():
            shutil.copytree(ROOT / src, target, symlinks=True, dirs_exist_ok=True, ignore=ignore)
        else:
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(ROOT / src, target)


def package_files() -> set[str]:
    """The package's files as a build sees them (what git tracks and the new files it does not
    ignore), by their path in the installed package (voxlight/gpu/... for gpu/...: the links'
    targets), the links themselves left out."""
    listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "voxlight", "gpu",
                             "service", "shaders"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return {path if path.startswith("voxlight/") else "voxlight/" + path for path in listed.splitlines()
            if not (ROOT / path).is_symlink() and (ROOT / path).exists()}  # (a link's target is listed itself)


def build_backend_at_hand() -> bool:
    """The interpreter's setuptools is the one pyproject.toml's build-system asks for (>= 77): the
    wheel is built with it, offline; else pip fetches it, as the image build does."""
    import setuptools

    return int(setuptools.__version__.split(".")[0]) >= 77


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> tuple[Path, Path]:
    """(the copied tree, the wheel pip built from it)."""
    base = tmp_path_factory.mktemp("image")
    src, dist = base / "src", base / "dist"
    copy_as_the_image_build_does(src)
    at_hand = build_backend_at_hand()
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--wheel-dir", str(dist),
                           *(["--no-build-isolation"] if at_hand else []), str(src)],
                          capture_output=True, text=True, timeout=600)
    if proc.returncode != 0 and not at_hand:
        pytest.skip(f"no setuptools >= 77 here and pip could not fetch one: {proc.stderr.strip()[-300:]}")
    assert proc.returncode == 0, proc.stderr
    (built,) = dist.glob("voxlight-*.whl")
    return src, built


def test_the_dockerfile_copies_what_the_package_s_links_point_to(tmp_path):
    sources = {src for src, _ in copied_sources()}
    assert {"pyproject.toml", "voxlight", "gpu", "service", "shaders"} <= sources, sources
    copy_as_the_image_build_does(tmp_path)
    links = [p for p in tmp_path.rglob("*") if p.is_symlink()]
    assert {p.relative_to(tmp_path).as_posix() for p in links} >= {"voxlight/gpu", "voxlight/service",
                                                                   "voxlight/shaders"}
    for link in links:  # a link copied without its target dangles in the image
        resolved = link.resolve()
        assert resolved.exists() and resolved.is_relative_to(tmp_path.resolve()), \
            f"{link.relative_to(tmp_path)} -> {os.readlink(link)}: the Dockerfile does not COPY its target"


def test_the_wheel_holds_every_package_file_as_a_file(wheel):
    src, built = wheel
    with zipfile.ZipFile(built) as z:
        entries = {i.filename: i for i in z.infolist() if ".dist-info/" not in i.filename}
        links = sorted(n for n, i in entries.items() if stat.S_ISLNK(i.external_attr >> 16))
        assert not links, f"links in the wheel: {links}"
        want = package_files()
        assert sorted(want - set(entries)) == [], "package files the wheel leaves out (pyproject.toml's packages)"
        assert sorted(set(entries) - want) == [], "files in the wheel that are not the package's"
        for name in sorted(want):
            assert z.read(name) == (src / name).read_bytes(), f"{name} differs from the checkout's"
    assert {"voxlight/shaders/raycast.comp", "voxlight/shaders/include/shading.glsl"} <= want
    assert any(n.startswith("voxlight/shaders/include/terms/") for n in want)


def test_the_shaders_preprocess_from_the_installed_wheel_as_from_the_checkout(wheel, tmp_path):
    """The installed package (the wheel unpacked, as pip installs a pure wheel) finds every include
    of the ray caster, the term lookups by their glob too."""
    _, built = wheel
    with zipfile.ZipFile(built) as z:
        z.extractall(tmp_path)
    probe = textwrap.dedent("""
        import json, sys
        sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in type(f).__module__]
        sys.path.insert(0, sys.argv[1])
        from voxlight.gpu import shaderlib
        _, files = shaderlib.preprocess("raycast.comp")
        print(json.dumps([str(shaderlib.shader_dir()), files]))
    """)
    import json

    from voxlight.gpu import shaderlib

    proc = subprocess.run([sys.executable, "-c", probe, str(tmp_path)], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "PYTHONPATH": ""})
    assert proc.returncode == 0, proc.stderr
    where, files = json.loads(proc.stdout)
    assert Path(where).resolve().is_relative_to(tmp_path.resolve()), where
    assert files == shaderlib.preprocess("raycast.comp")[1]
    assert any(f.startswith("include/terms/") for f in files), files
