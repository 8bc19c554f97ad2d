"""Image comparison against stored references with a tolerance; on failure an
amplified diff image is written to tests/artifacts/ (pygfx/vtk.js style)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

REFERENCES = Path(__file__).resolve().parent / "references"
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"


def assert_image_close(name: str, image: np.ndarray, mean_tol: float = 1.5, p99_tol: float = 24.0,
                       update: bool | None = None) -> None:
    """Compare an (h, w, c) uint8 image with references/<name>.png.

    mean_tol: mean absolute difference (0..255); p99_tol: 99th percentile of the
    per-pixel max channel difference.  VOXLIGHT_UPDATE_REFERENCES=1 rewrites.
    """
    from voxlight.encode import read_image, write_image

    ref_path = REFERENCES / f"{name}.png"
    if update is None:
        update = os.environ.get("VOXLIGHT_UPDATE_REFERENCES") == "1"
    if update or not ref_path.exists():
        if os.environ.get("CI") == "true" and not ref_path.exists():
            raise AssertionError(f"reference {ref_path} missing")
        REFERENCES.mkdir(exist_ok=True)
        write_image(str(ref_path), image)
        if not update:
            raise AssertionError(f"reference {ref_path} was missing; written now, check it and rerun")
        return
    assert_images_close(name, read_image(str(ref_path)), image, mean_tol, p99_tol)


def assert_images_close(name: str, ref: np.ndarray, image: np.ndarray, mean_tol: float = 1.5,
                        p99_tol: float = 24.0) -> None:
    """Compare two (h, w, c) uint8 images with the same tolerance (e.g. one frame from two replicas)."""
    from voxlight.encode import write_image

    assert ref.shape == image.shape, f"{name}: shape {image.shape} != reference {ref.shape}"
    diff = np.abs(ref.astype(np.int16) - image.astype(np.int16)).max(axis=2)
    mean, p99 = float(diff.mean()), float(np.percentile(diff, 99))
    if mean > mean_tol or p99 > p99_tol:
        ARTIFACTS.mkdir(exist_ok=True)
        amplified = np.clip(diff * 8, 0, 255).astype(np.uint8)
        write_image(str(ARTIFACTS / f"{name}-reference.png"), ref)
        write_image(str(ARTIFACTS / f"{name}-actual.png"), image)
        write_image(str(ARTIFACTS / f"{name}-diff.png"), np.dstack([amplified] * 3))
        raise AssertionError(f"{name}: mean diff {mean:.2f} (tol {mean_tol}), p99 {p99:.1f} (tol {p99_tol}); "
                             f"see {ARTIFACTS}/{name}-diff.png")
