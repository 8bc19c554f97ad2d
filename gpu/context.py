"""The one place an OpenGL context is created (and how its objects are let go).

EGL by default: Mesa llvmpipe on a machine without a GPU, the NVIDIA driver
where one exists.  The context must stay on the thread that created it
(moderngl issue #623); the service's render thread and the CLI each own one.
"""

from __future__ import annotations

import ctypes.util

import moderngl

REQUIRED_GL = 430  # compute shaders, SSBOs, image load/store


class GPUUnavailable(RuntimeError):
    """No usable OpenGL 4.3 context; the message names what is missing."""


def _missing_libraries() -> list[str]:
    wanted = {"EGL": "libegl1 (and libegl-mesa0)", "GL": "libgl1 (and libgl1-mesa-dri)", "gbm": "libgbm1"}
    return [pkg for lib, pkg in wanted.items() if ctypes.util.find_library(lib) is None]


def create_context(backend: str = "egl", device_index: int | None = None) -> moderngl.Context:
    """Create a standalone context (RendererConfig.gl_backend / egl_device; "default":
    glcontext's own choice).  Raises GPUUnavailable with the missing library or capability named.
    """
    kwargs = {"backend": backend} if backend != "default" else {}
    if device_index is not None and backend == "egl":
        kwargs["device_index"] = device_index
    try:
        ctx = moderngl.create_standalone_context(require=REQUIRED_GL, gc_mode="context_gc", **kwargs)
    except Exception as exc:  # moderngl raises plain Exception with the loader's text
        missing = _missing_libraries()
        hint = f"; missing Debian packages: {', '.join(missing)}" if missing else ""
        raise GPUUnavailable(
            f"cannot create an OpenGL {REQUIRED_GL // 100}.{REQUIRED_GL % 100 // 10} context with "
            f"backend {backend!r}: {exc}{hint}") from exc
    if ctx.version_code < REQUIRED_GL:
        version = ctx.info.get("GL_VERSION", "?")
        ctx.release()
        raise GPUUnavailable(f"OpenGL {version} is too old: voxlight needs 4.3 (compute shaders)")
    return ctx


def describe(ctx: moderngl.Context) -> dict:
    return {
        "renderer": ctx.info.get("GL_RENDERER"),
        "version": ctx.info.get("GL_VERSION"),
        "vendor": ctx.info.get("GL_VENDOR"),
        "max_3d_texture_size": ctx.info.get("GL_MAX_3D_TEXTURE_SIZE"),
    }


def release_values(held: dict) -> None:
    """Release every GL object (anything with a `release()`) a dict holds, and empty it."""
    for obj in held.values():
        obj.release()
    held.clear()


def release_fields(owner, *names: str) -> None:
    """Release the GL objects (anything with a `release()`) that `owner` holds in its attributes
    `names`, and set those to None, so that a second release (or an eviction after a close) finds
    nothing to release; an attribute already None is left alone."""
    for name in names:
        held = getattr(owner, name)
        if held is not None:
            held.release()
            setattr(owner, name, None)
