"""Image quality of a benchmark's frame against its renderer's own high-quality render:
mean FLIP (flip-evaluator, LDR) and SSIM (scikit-image) over the pixels the anatomy covers.

The metrics are bench/quality.py's `metrics()`; this file adds what the peer benchmark needs
beyond it: the coverage mask for frames composited over black (VTK's come back opaque, so
alpha cannot tell the anatomy from the background) and voxlight's reference renderer at the
settings the peer table quotes.

Used by bench/vtk_peer.py: each renderer's frame against that renderer's own reference
(the shading models differ, so a frame is never judged against another renderer's picture):
voxlight at 4 samples per voxel with every illumination block at full resolution, VTK at a
0.25 mm sample distance and one ray per pixel.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from quality import _float_rgb, metrics  # noqa: F401  (metrics: re-exported for the peer benchmark)

# A pixel belongs to the anatomy when either frame differs from the black background by more
# than this (of 1) in some channel.
COVERED_ABOVE = 2.0 / 255.0
REFERENCE_SAMPLES_PER_VOXEL = 4.0
REFERENCE_SEEDS = 4  # jittered voxlight reference frames averaged
REFERENCE_VTK_SAMPLE_DISTANCE_MM = 0.25
FULL_RESOLUTION_ILLUMINATION = 1 << 31  # illumination voxels: no block coarsened


def covered_on_black(*images: np.ndarray) -> np.ndarray:
    """Pixels where any of the frames (composited over black) shows something."""
    return np.logical_or.reduce([_float_rgb(im).max(axis=2) > COVERED_ABOVE for im in images])


def against_own_reference(reference: np.ndarray, test: np.ndarray) -> dict:
    """FLIP / SSIM (rounded) of a frame over black against its own renderer's reference."""
    m = metrics(reference, test, covered_on_black(reference, test))
    return {"flip": round(m["flip"], 4), "ssim": round(m["ssim"], 4)}


def mean_luminance(image: np.ndarray, mask: np.ndarray) -> float:
    """Mean Rec. 709 luma of the covered pixels (0..1): how bright two renderers' pictures are."""
    rgb = _float_rgb(image)[np.asarray(mask, bool)]
    return float((rgb @ np.array([0.2126, 0.7152, 0.0722], np.float32)).mean())


class VoxlightReference:
    """voxlight's own high-quality render of a request: every illumination block at full
    resolution, converged, REFERENCE_SAMPLES_PER_VOXEL samples per voxel, every ray cast, jittered
    frames of REFERENCE_SEEDS seeds averaged.  Shares the GL context of the renderer under test."""

    def __init__(self, ctx, volume, key: str = "reference"):
        from voxlight.gpu.renderer import Renderer

        self.renderer = Renderer(memory_budget_bytes=8 << 30, illumination_voxels=FULL_RESOLUTION_ILLUMINATION,
                                 ctx=ctx)
        self.key = key
        self.renderer.add_volume(key, volume)

    def render(self, request) -> np.ndarray:
        """uint8 RGBA, the mean of the seeds' frames."""
        frames = []
        for seed in range(1, REFERENCE_SEEDS + 1):
            req = dataclasses.replace(request, samples_per_voxel=REFERENCE_SAMPLES_PER_VOXEL, seed=seed,
                                      converge=True, refine_steps=0, adaptive_tolerance=0)
            frames.append(self.renderer.render(self.key, req).rgba.astype(np.float32))
        return (np.mean(frames, axis=0) + 0.5).astype(np.uint8)

    def close(self) -> None:
        self.renderer.close()
