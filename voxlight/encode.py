"""Image encoding with OpenImageIO: PNG (lossless, fast compression level),
JPEG and WebP for interaction frames.  A PNG may carry text chunks (tEXt:
what the frame was rendered with, voxlight/metadata.py).

OpenImageIO's Python bindings (3.2) expose no IOProxy, so frames cannot be
encoded straight into memory; we write to a file in a memory-backed
directory (/dev/shm when present) and read the bytes back.
"""

from __future__ import annotations

import os
import tempfile
import threading
from contextlib import contextmanager

import numpy as np
import OpenImageIO as oiio

FORMATS = {"png": ".png", "jpeg": ".jpg", "jpg": ".jpg", "webp": ".webp"}
MEDIA_TYPES = {"png": "image/png", "jpeg": "image/jpeg", "jpg": "image/jpeg", "webp": "image/webp"}
PNG_COMPRESSION = 1  # zlib level: fast; diagnostic frames stay lossless

_TMP_DIR = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
_counter = 0
_lock = threading.Lock()


class EncodeError(RuntimeError):
    pass


def _temp_path(ext: str) -> str:
    global _counter
    with _lock:
        _counter += 1
        n = _counter
    return os.path.join(_TMP_DIR or tempfile.gettempdir(), f"voxlight-{os.getpid()}-{n}{ext}")


@contextmanager
def _scratch(ext: str):
    """A temporary file's path in the memory-backed directory, removed afterwards."""
    path = _temp_path(ext)
    try:
        yield path
    finally:
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass


def format_of(path: str) -> str:
    """png | jpeg | webp from an output file name (.png, .jpg, .jpeg, .webp; none: png)."""
    suffix = os.path.splitext(str(path))[1].lstrip(".").lower() or "png"
    if suffix not in FORMATS:
        raise EncodeError(f"output must end in .png, .jpg or .webp, got {str(path)!r}")
    return "jpeg" if suffix == "jpg" else suffix


def write_image(path: str, rgba: np.ndarray, fmt: str | None = None, quality: int = 90,
                text: dict[str, str] | None = None) -> None:
    """Write an (h, w, 3|4) uint8 image; JPEG drops alpha; a PNG gets `text` as tEXt chunks
    (keys and values in ASCII)."""
    fmt = (fmt or os.path.splitext(path)[1].lstrip(".") or "png").lower()
    if fmt not in FORMATS:
        raise EncodeError(f"unsupported image format {fmt!r}; use png, jpeg or webp")
    img = np.ascontiguousarray(rgba, dtype=np.uint8)
    if fmt in ("jpeg", "jpg") and img.shape[2] == 4:
        img = np.ascontiguousarray(img[:, :, :3])
    h, w, c = img.shape
    spec = oiio.ImageSpec(w, h, c, oiio.UINT8)
    if fmt == "png":
        spec.attribute("png:compressionLevel", PNG_COMPRESSION)
        for key, value in (text or {}).items():
            spec.attribute(key, value)
    else:
        spec.attribute("Compression", f"{'jpeg' if fmt != 'webp' else 'webp'}:{int(quality)}")
    out = oiio.ImageOutput.create(path)
    if out is None or not out.open(path, spec):
        raise EncodeError(f"cannot open {path} for writing: {oiio.geterror()}")
    ok = out.write_image(img)
    out.close()
    if not ok:
        raise EncodeError(f"cannot encode {fmt}: {out.geterror()}")


def encode_image(rgba: np.ndarray, fmt: str = "png", quality: int = 90,
                 text: dict[str, str] | None = None) -> bytes:
    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise EncodeError(f"unsupported image format {fmt!r}; use png, jpeg or webp")
    with _scratch(FORMATS[fmt]) as path:
        write_image(path, rgba, fmt, quality, text)
        with open(path, "rb") as f:
            return f.read()


def read_text(path: str) -> dict[str, str]:
    """A PNG's text chunks (the attributes OpenImageIO reads that are strings, its own left out)."""
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise EncodeError(f"cannot read {path}: {oiio.geterror()}")
    try:
        return {a.name: a.value for a in inp.spec().extra_attribs
                if isinstance(a.value, str) and not a.name.startswith("oiio:")}
    finally:
        inp.close()


def read_image(path: str) -> np.ndarray:
    """Read an image as (h, w, c) uint8 (tests and references)."""
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise EncodeError(f"cannot read {path}: {oiio.geterror()}")
    try:
        return np.asarray(inp.read_image(format=oiio.UINT8))
    finally:
        inp.close()


def decode_image(data: bytes, ext: str = ".png") -> np.ndarray:
    """An encoded image's pixels, (h, w, c) uint8."""
    with _scratch(ext) as path:
        with open(path, "wb") as f:
            f.write(data)
        return read_image(path)


ANIMATION_TYPES = {"gif": "image/gif", "webp": "image/webp", "mp4": "video/mp4"}
"""The animations `encode_animation` writes and their media types."""


def encode_animation(frames: list[np.ndarray], fps: int = 12, fmt: str = "gif", quality: int = 90) -> bytes:
    """A looping animation of (h, w, 3|4) uint8 frames of one size, `fps` frames a second: an
    animated GIF (OpenImageIO; GIF counts in hundredths: 12 is 8/100 s a frame), an animated WebP
    (Pillow's libwebp, lossy at `quality`) or an H.264 MP4 (the ffmpeg of imageio-ffmpeg, yuv420p
    for every player: an odd edge is padded by repeating the last row or column; `quality` maps to
    x264's constant rate factor, 90 -> 20)."""
    if fmt not in ANIMATION_TYPES:
        raise EncodeError(f"unsupported animation format {fmt!r}; use {', '.join(ANIMATION_TYPES)}")
    if not frames:
        raise EncodeError("an animation needs at least one frame")
    images = [np.ascontiguousarray(f[..., :3], dtype=np.uint8) for f in frames]
    h, w, _ = images[0].shape
    if any(i.shape != (h, w, 3) for i in images):
        raise EncodeError("an animation's frames must have one size")
    if fmt == "webp":
        return _animated_webp(images, fps, quality)
    if fmt == "mp4":
        return _mp4(images, fps, quality)
    specs = []
    for _ in images:
        spec = oiio.ImageSpec(w, h, 3, oiio.UINT8)
        spec.attribute("FramesPerSecond", oiio.TypeRational, (int(fps), 1))
        specs.append(spec)
    with _scratch(".gif") as path:
        out = oiio.ImageOutput.create(path)
        if out is None or not out.open(path, specs):
            raise EncodeError(f"cannot open {path} for writing: {oiio.geterror()}")
        for k, img in enumerate(images):
            if (k and not out.open(path, specs[k], "AppendSubimage")) or not out.write_image(img):
                out.close()
                raise EncodeError(f"cannot encode the animation's frame {k}: {out.geterror()}")
        out.close()
        with open(path, "rb") as f:
            return f.read()


def _animated_webp(images: list[np.ndarray], fps: int, quality: int) -> bytes:
    # OpenImageIO's WebP writer takes one image (no subimages): Pillow's, with libwebp's animation
    import io

    from PIL import Image

    frames = [Image.fromarray(img, "RGB") for img in images]
    out = io.BytesIO()
    frames[0].save(out, format="WEBP", save_all=True, append_images=frames[1:], duration=round(1000 / fps),
                   loop=0, quality=int(quality), method=2)
    return out.getvalue()


def _mp4(images: list[np.ndarray], fps: int, quality: int) -> bytes:
    import imageio_ffmpeg

    h, w, _ = images[0].shape
    pad = ((0, h % 2), (0, w % 2), (0, 0))  # yuv420p needs even edges
    crf = round(51 - 0.34 * int(quality))  # quality 90 -> 20, 100 -> 17, 1 -> 51
    with _scratch(".mp4") as path:
        writer = imageio_ffmpeg.write_frames(
            path, (w + w % 2, h + h % 2), fps=int(fps), codec="libx264", pix_fmt_in="rgb24", pix_fmt_out="yuv420p",
            macro_block_size=1, quality=None, ffmpeg_log_level="error",
            output_params=["-crf", str(crf), "-preset", "veryfast", "-movflags", "+faststart"])
        try:
            writer.send(None)  # start ffmpeg
            for img in images:
                writer.send(np.ascontiguousarray(np.pad(img, pad, mode="edge")))
        except (OSError, RuntimeError) as exc:
            raise EncodeError(f"cannot encode the MP4: {exc}") from None
        finally:
            writer.close()
        with open(path, "rb") as f:
            return f.read()
