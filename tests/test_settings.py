"""One configuration: every knob is a validated setting listed in docs/settings.md,
the renderer gets its configuration from them, and the GPU code reads no environment."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
from pydantic import ValidationError

from voxlight.config import RendererConfig
from voxlight.service.settings import Settings, reference, renderer_config

ROOT = Path(__file__).resolve().parents[1]


def test_the_settings_reference_is_current():
    doc = (ROOT / "docs" / "settings.md").read_text()
    assert doc == reference(), "regenerate: python -m voxlight.service.settings > docs/settings.md"
    for name, f in Settings.model_fields.items():
        assert f.description, f"setting {name} needs a description"


def test_every_renderer_knob_is_a_setting():
    s = Settings(gpu_memory_budget=123 << 20, gl_backend="default", egl_device=1, illumination_voxels=4096,
                 bake_illumination=False, prelit_max_bytes=7, raycast_local_size="4x16", dispatch_band_rows=32,
                 lao_directions_per_step=2, scatter_directions_per_step=3, averaged_frames=5,
                 illumination_store_bytes=9 << 20)
    config = renderer_config(s)
    default = RendererConfig()
    changed = {f.name for f in dataclasses.fields(RendererConfig)
               if getattr(config, f.name) != getattr(default, f.name)}
    assert changed == {f.name for f in dataclasses.fields(RendererConfig)} - {"illumination"}
    assert config.raycast_local_size == (4, 16)
    # but where the illumination states are stored: in the data directory (which the renderer has not)
    stored = renderer_config(Settings())
    assert stored.illumination_store_dir == str(Settings().data_dir / ".illumination")
    assert dataclasses.replace(stored, illumination_store_dir=None) == default, \
        "the settings' defaults are the renderer's"


@pytest.mark.parametrize("env, value", [("VOXLIGHT_QUEUE_SIZE", "0"), ("VOXLIGHT_RAYCAST_LOCAL_SIZE", "8"),
                                        ("VOXLIGHT_ILLUMINATION_VOXELS", "-1"), ("VOXLIGHT_LOG_LEVEL", "loud"),
                                        ("VOXLIGHT_MAX_IMAGE_SIZE", "9000")])
def test_bad_settings_are_refused_with_their_name(monkeypatch, env, value):
    monkeypatch.setenv(env, value)
    with pytest.raises(ValidationError, match=env.removeprefix("VOXLIGHT_").lower()):
        Settings()


def test_gpu_code_reads_no_environment():
    readers = [f"{p.relative_to(ROOT)}:{i}" for p in (ROOT / "gpu").rglob("*.py")
               for i, line in enumerate(p.read_text().splitlines(), 1)
               if re.search(r"\bos\.environ|\bgetenv\(", line)]
    assert not readers, readers


def test_the_data_directory_is_per_user_and_outside_the_checkout(monkeypatch, tmp_path):
    monkeypatch.delenv("VOXLIGHT_DATA_DIR", raising=False)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    assert Settings().data_dir == tmp_path / "xdg" / "voxlight"
    monkeypatch.delenv("XDG_DATA_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert Settings().data_dir == tmp_path / "home" / ".local" / "share" / "voxlight"
    monkeypatch.setenv("VOXLIGHT_DATA_DIR", str(tmp_path / "mine"))
    assert Settings().data_dir == tmp_path / "mine"
