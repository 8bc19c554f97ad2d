"""Voxel arrays that reach the render process without being copied through its pipe.

A volume handed to the render process is pickled through a pipe: for a 512x512x400 int16 CT
(210 MB) that trip took 1.8-2.6 s on the shared 2 cores, most of the first frame after a DICOMweb
fetch (BENCHMARKS.md, "DICOMweb cold open").  An array made by `shared_empty` lives in an
anonymous in-memory file (memfd) instead: whoever fills it (the fetch decodes each instance
straight into it) writes the pages the render process then maps, and a Volume around it pickles
as a reference (`shared_ref`), not as its bytes.  The render process maps it copy-on-write, so
nothing it does can change the service's copy.

An uploaded volume is stored as a .npy file first (service/store.py); `shared_file` maps that file
read-only, so the service holds no heap copy of its voxels and the render process maps the same
page-cache pages (a 512x512x1100 int16 upload took 2.6 s through the pipe; by reference 7 ms).

Linux only (memfd, /proc/<pid>/fd); elsewhere `shared_empty` gives an ordinary array, `shared_file`
reads the file, and volumes travel as before.  The file lives while the creating process holds the array (its descriptor is
closed with it), so a render process restarted later maps it again.
"""

from __future__ import annotations

import mmap
import os
import weakref
from dataclasses import dataclass

import numpy as np

_SHARED: "weakref.WeakValueDictionary[int, np.ndarray]" = weakref.WeakValueDictionary()
"""Base arrays made here, by the address of their first byte: how `shared_ref` knows one."""
_FILES: dict[int, tuple[int, int]] = {}
"""(descriptor, offset of the array in its file) of each of them, by the same address."""


@dataclass(frozen=True)
class SharedRef:
    """Where another process of this machine finds an array of `shared_empty`."""

    pid: int
    fd: int
    shape: tuple[int, ...]
    dtype: str
    offset: int = 0  # where the array starts in the file (a .npy file's header comes first)


def shared_empty(shape, dtype) -> np.ndarray:
    """An uninitialised C-ordered array in a memfd (an ordinary np.empty where there is none)."""
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if nbytes == 0 or not hasattr(os, "memfd_create"):
        return np.empty(shape, dtype)
    try:
        fd = os.memfd_create("voxlight-volume", os.MFD_CLOEXEC)
    except OSError:
        return np.empty(shape, dtype)
    try:
        os.close(os.open(f"/proc/{os.getpid()}/fd/{fd}", os.O_RDONLY))  # how `attach` reaches it: is /proc there?
        os.ftruncate(fd, nbytes)
        buf = mmap.mmap(fd, nbytes, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
    except OSError:
        os.close(fd)
        return np.empty(shape, dtype)
    arr = np.ndarray(shape, dtype, buffer=buf)  # its views have it as their base: it lives while they do
    _register(arr, fd, 0)
    return arr


def shared_copy(arr: np.ndarray) -> np.ndarray:
    """`arr` copied into a `shared_empty` array."""
    out = shared_empty(arr.shape, arr.dtype)
    out[...] = arr
    return out


def shared_file(path) -> np.ndarray:
    """The array of a .npy file mapped read-only, its descriptor kept open while the array lives
    (so another process reaches it by `shared_ref` even once the file is removed); the file read
    into an ordinary array where it cannot be mapped so."""
    fmt = np.lib.format
    with open(path, "rb") as fh:
        read_header = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}.get(fmt.read_magic(fh))
        if read_header is None:
            return np.load(path, allow_pickle=False)
        shape, fortran, dtype = read_header(fh)
        offset = fh.tell()
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if fortran or dtype.hasobject or nbytes == 0 or not os.path.isdir(f"/proc/{os.getpid()}/fd"):
        return np.load(path, allow_pickle=False)
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    try:
        buf = mmap.mmap(fd, offset + nbytes, mmap.MAP_SHARED, mmap.PROT_READ)
    except (OSError, ValueError):
        os.close(fd)
        return np.load(path, allow_pickle=False)
    arr = np.ndarray(shape, dtype, buffer=buf, offset=offset)
    _register(arr, fd, offset)
    return arr


def _register(arr: np.ndarray, fd: int, offset: int) -> None:
    key = arr.__array_interface__["data"][0]
    _SHARED[key] = arr
    _FILES[key] = (fd, offset)
    weakref.finalize(arr, _release, key, fd)  # the file goes with the last view of it


def _release(key: int, fd: int) -> None:
    if _FILES.get(key, (None,))[0] == fd:
        del _FILES[key]
    os.close(fd)


def shared_ref(arr: np.ndarray) -> SharedRef | None:
    """The reference to pickle instead of `arr`, if `arr` is a whole array of `shared_empty` or
    `shared_file`."""
    key = arr.__array_interface__["data"][0]
    base = _SHARED.get(key)
    if base is None or key not in _FILES or not arr.flags.c_contiguous or arr.nbytes != base.nbytes:
        return None
    fd, offset = _FILES[key]
    return SharedRef(os.getpid(), fd, tuple(arr.shape), arr.dtype.str, offset)


def attach(ref: SharedRef) -> np.ndarray:
    """The array behind `ref`, mapped copy-on-write (its writes stay in this process)."""
    dtype = np.dtype(ref.dtype)
    nbytes = int(np.prod(ref.shape, dtype=np.int64)) * dtype.itemsize
    if ref.pid == os.getpid():  # the same process (a pickle round trip): its own array
        base = _SHARED.get(_key_of(ref))
        if base is not None:
            return base.reshape(ref.shape)
    with open(f"/proc/{ref.pid}/fd/{ref.fd}", "rb") as fh:
        buf = mmap.mmap(fh.fileno(), ref.offset + nbytes, access=mmap.ACCESS_COPY)
    return np.ndarray(ref.shape, dtype, buffer=buf, offset=ref.offset)


def _key_of(ref: SharedRef) -> int:
    for key, (fd, _) in _FILES.items():
        if fd == ref.fd:
            return key
    return -1
