"""Dispatch by path: folder / .zip / file suffix -> the format's reader (voxlight/io/formats.py)."""
from __future__ import annotations

import json
import os
import shutil
import stat
import tempfile
import zipfile
from pathlib import Path, PurePosixPath

from ..volume import Volume, VolumeError
from . import formats
from ._common import check_time, described, listing, name_of, reason, value_of

SUPPORTED = ("DICOM series (folder or .zip)",) + tuple(
    s + (" (+ companions)" if f.companions and f.primary else "") for f in formats.FORMATS if f.name != "dicom"
    for s in f.suffixes) + (".zip of any of these",)

# Extracted size limit of a .zip (zip-bomb guard).
ZIP_MAX_BYTES = 8 << 30
ZIP_MAX_MEMBERS = 100_000

def _is_sidecar(p: Path) -> bool:
    """A .json that describes raw voxels (not any metadata file)."""
    try:
        if p.stat().st_size > (1 << 20):
            return False
        meta = json.loads(p.read_text(encoding="utf-8"))
    except Exception:
        return False
    return isinstance(meta, dict) and any(k in meta for k in ("shape", "dims_xyz", "dims", "size")) and (
        "data_file" in meta or p.with_suffix(".raw").is_file()
    )


def _find_primary(folder: Path, where: str) -> Path | None:
    """The one non-DICOM volume file in a folder (any depth), else None (-> DICOM)."""
    cands = []
    for root, dirs, names in os.walk(folder):
        dirs[:] = [d for d in dirs if not d.startswith(".") and d != "__MACOSX"]
        for n in names:
            if n.startswith("."):
                continue
            p = Path(root) / n
            fmt = formats.format_of(n)
            # a .json is a volume only when it describes raw voxels (not any metadata file)
            if fmt is not None and fmt.primary and (fmt.name != "raw+json" or _is_sidecar(p)):
                cands.append(p)
    if len(cands) > 1:
        shown = listing(sorted(str(c.relative_to(folder)) for c in cands))
        raise VolumeError(f"{name_of(where)}: holds several volumes ({shown}); give one volume per upload")
    return cands[0] if cands else None


def _extract_zip(zpath: Path, dest: Path) -> None:
    try:
        zf = zipfile.ZipFile(zpath)
    except zipfile.BadZipFile as e:
        raise VolumeError(f"{name_of(zpath)}: not a valid zip archive (bad header): {reason(e)}") from None
    with zf:
        infos = [i for i in zf.infolist() if not i.is_dir()]
        if not infos:
            raise VolumeError(f"{name_of(zpath)}: empty zip archive")
        if len(infos) > ZIP_MAX_MEMBERS:
            raise VolumeError(f"{name_of(zpath)}: too many files in the zip ({len(infos)})")
        if sum(i.file_size for i in infos) > ZIP_MAX_BYTES:
            raise VolumeError(f"{name_of(zpath)}: zip would extract to more than {ZIP_MAX_BYTES >> 30} GiB")
        root = dest.resolve()
        budget = ZIP_MAX_BYTES
        for info in infos:
            name = info.filename
            pp = PurePosixPath(name.replace("\\", "/"))
            if pp.is_absolute() or ".." in pp.parts or (pp.parts and ":" in pp.parts[0]):
                raise VolumeError(f"{name_of(zpath)}: unsafe path in zip (path traversal): {value_of(name)}")
            mode = (info.external_attr >> 16) & 0o170000
            if mode == stat.S_IFLNK:
                raise VolumeError(f"{name_of(zpath)}: zip holds a symbolic link {value_of(name)}; refused")
            target = (root / pp).resolve()
            if root not in target.parents:
                raise VolumeError(f"{name_of(zpath)}: unsafe path in zip (path traversal): {value_of(name)}")
            target.parent.mkdir(parents=True, exist_ok=True)
            try:
                with zf.open(info) as src, open(target, "wb") as dst:
                    while True:
                        check_time()
                        chunk = src.read(1 << 20)
                        if not chunk:
                            break
                        budget -= len(chunk)
                        if budget < 0:
                            raise VolumeError(f"{name_of(zpath)}: zip extracts to too much data")
                        dst.write(chunk)
            except VolumeError:
                raise
            except (zipfile.BadZipFile, RuntimeError, EOFError, OSError, ValueError, NotImplementedError) as e:
                raise VolumeError(f"{name_of(zpath)}: corrupt or truncated zip member {value_of(name)}: {reason(e)}") from None


def _load_folder(folder: Path, name: str, where: str) -> Volume:
    primary = _find_primary(folder, where)
    if primary is not None:
        return _load_file(primary, name)
    from .dicom import load_dicom

    try:
        return load_dicom(folder, name)
    except VolumeError as e:
        own = f"{name_of(folder)}: "
        if str(e).startswith(own):
            raise VolumeError(f"{name_of(where)}: " + str(e)[len(own):]) from None
        raise


def _load_file(p: Path, name: str, workdir: Path | None = None) -> Volume:
    if p.name.lower().endswith(formats.ZIP_SUFFIX):
        # The archive is unpacked into `workdir` when given (the service's upload work space,
        # which its start-up clears after a crash: a DICOM series must not outlive one in the
        # system's temporary directory), else into a temporary directory.
        with tempfile.TemporaryDirectory(prefix="voxlight-zip-", dir=workdir) as tmp:
            _extract_zip(p, Path(tmp))
            return _load_folder(Path(tmp), name, p.name)
    fmt = formats.format_of(p.name)
    if fmt is not None:
        return fmt.load(p, name)
    # no or an unknown suffix: a single DICOM file?
    from .dicom import _read_header, load_dicom
    if _read_header(p) is not None:
        return load_dicom([p], name)
    raise VolumeError(
        f"{name_of(p)}: unknown file type / extension {p.suffix or '(none)'!r}; supported: " + ", ".join(SUPPORTED)
    )


def load_volume(path: str | os.PathLike, name: str | None = None, *, workdir: str | os.PathLike | None = None) -> Volume:
    """Load a volume file, folder or zip and bring it to the LPS patient frame.

    `workdir`: where a zip is unpacked (default: the system's temporary directory).

    Raises VolumeError (a ValueError) with a clear message for anything that
    is not a loadable volume.
    """
    try:
        p = Path(path)
    except TypeError:
        raise VolumeError(f"not a path: {value_of(path)}") from None
    if not p.exists():
        raise VolumeError(f"{p}: no such file or folder")
    vname = name or (formats.stem(p.name) if p.is_file() else p.name) or "volume"
    try:
        if p.is_dir():
            return _load_folder(p, vname, p.name or str(p))
        return _load_file(p, vname, Path(workdir) if workdir is not None else None)
    except VolumeError:
        raise
    except MemoryError:
        raise VolumeError(f"{name_of(p)}: volume too large for memory") from None
    except RecursionError:
        raise VolumeError(f"{name_of(p)}: corrupt file (recursion)") from None
    except Exception as e:  # any library failure becomes a clear VolumeError
        raise VolumeError(f"{name_of(p)}: cannot load ({described(e)})") from None
