"""The command line as batch clients use it: JSON out, images on disk, clear
errors with non-zero exit codes."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from voxlight.encode import read_image


def voxlight(*args, check=True):
    proc = subprocess.run([sys.executable, "-m", "voxlight.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=300)
    if check and proc.returncode != 0:
        raise AssertionError(f"voxlight {' '.join(map(str, args))} failed:\n{proc.stderr}")
    return proc


def test_info_reports_geometry_as_json(shared_data):
    out = json.loads(voxlight("info", shared_data / "ct_head_cthead" / "cthead.nii.gz").stdout)
    assert out["shape"] == [256, 256, 113]
    assert out["spacing"] == [1.0, 1.0, 2.0]
    assert out["extent_mm"] == [256.0, 256.0, 226.0]
    assert out["modality"] == "CT"
    assert out["range"] == [-1024.0, 2248.0]
    assert out["orientation"]["frame"] == "LPS"


def test_render_writes_png_and_turntable(tmp_path):
    out = tmp_path / "demo.png"
    proc = voxlight("render", "demo", "-o", out, "--preset", "CT-Bone", "--mode", "diffuse",
                    "--size", "96x64", "--azimuth", "30", "--converge")  # one frame alone is one averaged pass
    status = json.loads(proc.stdout.splitlines()[-1])
    assert status["converged"] is True
    img = read_image(str(out))
    assert img.shape == (64, 96, 4)
    assert img[..., :3].mean() > 5
    voxlight("render", "demo", "-o", tmp_path / "turn.jpg", "--size", "48x48", "--turntable", "3",
             "--mode", "emission")
    frames = [read_image(str(tmp_path / f"turn_{i:03d}.jpg")) for i in range(3)]
    assert all(f.shape == (48, 48, 3) for f in frames)
    assert np.abs(frames[0].astype(int) - frames[1]).mean() > 1, "turntable frames differ"


def test_a_turntable_into_a_gif_webp_or_mp4_is_one_animation(tmp_path):
    """--turntable N into a .gif, .webp or .mp4: one looping animation of N frames, encoded as the
    service's /turntable encodes (voxlight/encode.py encode_animation); a .gif without N is a usage error."""
    from PIL import Image

    for fmt in ("gif", "webp"):
        out = tmp_path / f"turn.{fmt}"
        proc = voxlight("render", "demo", "-o", out, "--size", "32x32", "--turntable", "4", "--mode", "emission",
                        "--fps", "10")
        assert json.loads(proc.stdout.splitlines()[-1])["frames"] == 4
        with Image.open(out) as im:
            assert im.n_frames == 4 and im.size == (32, 32)
            frames = []
            for i in range(4):
                im.seek(i)
                frames.append(np.asarray(im.convert("RGB"), dtype=int))
            assert np.abs(frames[0] - frames[1]).mean() > 1, "the frames turn"
            assert im.info.get("duration") == 100, "10 frames a second"
    out = tmp_path / "turn.mp4"
    voxlight("render", "demo", "-o", out, "--size", "32x32", "--turntable", "4", "--mode", "emission")
    assert out.read_bytes()[4:8] == b"ftyp"
    assert not list(tmp_path.glob("turn_*")), "no frame files beside the animation"
    proc = voxlight("render", "demo", "-o", tmp_path / "x.gif", "--size", "32x32", check=False)
    assert proc.returncode == 2 and "--turntable" in proc.stderr, proc.stderr
    proc = voxlight("render", "demo", "-o", tmp_path / "x.gif", "--turntable", "4", "--fps", "0", check=False)
    assert proc.returncode == 2 and "--fps" in proc.stderr, proc.stderr  # said before the frames are cast


def test_the_cli_renders_the_front_ends_default_view(tmp_path):
    """Without --azimuth the CLI's frame is the viewer's and the service's (voxlight/camera.py
    DEFAULT_VIEW, DEFAULT_LIGHT), not the model's anterior view: its PNG text says the camera."""
    from PIL import Image

    from voxlight.camera import DEFAULT_LIGHT, DEFAULT_VIEW

    out = tmp_path / "default.png"
    voxlight("render", "demo", "-o", out, "--size", "16x16", "--mode", "emission")
    with Image.open(out) as im:
        camera, light = json.loads(im.text["voxlight:camera"]), json.loads(im.text["voxlight:light"])
    assert {k: camera[k] for k in DEFAULT_VIEW} == DEFAULT_VIEW and light == DEFAULT_LIGHT, (camera, light)


def test_render_exposure_and_fit(tmp_path):
    def render(*extra):
        out = tmp_path / f"e{len(list(tmp_path.iterdir()))}.png"
        voxlight("render", "demo", "-o", out, "--mode", "lao_diffuse", "--size", "48x48", "--converge", *extra)
        return read_image(str(out)).astype(float)
    base, bright, whole = render(), render("--exposure", "2"), render("--fit", "volume")
    covered = base[..., :3].max(axis=2) > 30
    assert bright[..., :3][covered].mean() > 1.3 * base[..., :3][covered].mean()
    assert (whole[..., :3].max(axis=2) > 30).sum() < 0.85 * covered.sum()
    proc = voxlight("render", "demo", "-o", tmp_path / "x.png", "--exposure", "0", check=False)
    assert proc.returncode == 2 and "exposure" in proc.stderr


@pytest.mark.parametrize("args, message", [
    (["render", "demo", "-o", "x.png", "--preset", "No-Such-Preset"], "preset"),
    (["render", "/nonexistent/file.nii", "-o", "x.png"], "nonexistent"),
    (["render", "demo", "-o", "x.bmp"], ".png"),
    (["info", "/nonexistent/folder"], "nonexistent"),
])
def test_errors_go_to_stderr_with_nonzero_exit(args, message, tmp_path):
    proc = voxlight(*args, check=False)
    assert proc.returncode != 0
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


def test_bad_size_is_a_usage_error():
    proc = voxlight("render", "demo", "-o", "x.png", "--size", "big", check=False)
    assert proc.returncode == 2 and "512x512" in proc.stderr


def test_context_failure_names_the_problem():
    from voxlight.gpu.context import GPUUnavailable, create_context

    with pytest.raises(GPUUnavailable, match="no-such-backend"):
        create_context(backend="no-such-backend")


def test_exit_codes_say_what_failed(tmp_path):
    from voxlight.cli import EXIT_NO_GPU, EXIT_SERVICE, EXIT_USAGE
    from service_process import free_port

    assert voxlight("render", "demo", "-o", "x.png", "--mode", "xray", check=False).returncode == EXIT_USAGE
    assert voxlight("render", "demo", "-o", "x.png", "--lao-directions", "0", check=False).returncode == EXIT_USAGE
    down = voxlight("render", "demo", "-o", tmp_path / "x.png", "--server", f"http://127.0.0.1:{free_port()}",
                    check=False)
    assert down.returncode == EXIT_SERVICE and "cannot reach" in down.stderr
    import os
    bad = subprocess.run([sys.executable, "-m", "voxlight.cli", "render", "demo", "-o", str(tmp_path / "z.png")],
                         capture_output=True, text=True, timeout=300,
                         env={**os.environ, "VOXLIGHT_RAYCAST_LOCAL_SIZE": "huge"})
    assert bad.returncode == EXIT_USAGE and "VOXLIGHT_RAYCAST_LOCAL_SIZE" in bad.stderr, bad.stderr
    env = {**os.environ, "VOXLIGHT_GL_BACKEND": "no-such-backend"}
    proc = subprocess.run([sys.executable, "-m", "voxlight.cli", "render", "demo", "-o", str(tmp_path / "y.png"),
                           "--size", "32x32"], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == EXIT_NO_GPU and "no-such-backend" in proc.stderr and "Traceback" not in proc.stderr


def test_render_writes_what_it_shows_into_the_png(tmp_path):
    """The same text chunks as the service's PNG frames (voxlight/metadata.py)."""
    from voxlight import metadata
    from voxlight.encode import read_text

    out = tmp_path / "scratch" / "head.png"
    voxlight("render", "demo", "-o", out, "--preset", "CT-Bone", "--mode", "diffuse", "--size", "48x48",
             "--azimuth", "30", "--tf-shift", "100", "--tf-scale", "1.5", "--clip-min", "0", "0", "0.5", "--converge")
    meta = metadata.parse(read_text(str(out)))
    from voxlight.demo import demo_volume
    assert meta["volume"] == {"id": None, "name": demo_volume().label()}  # the header's label
    assert (meta["mode"], meta["preset"]) == ("diffuse", "CT-Bone")
    # the light: the front ends' default, the viewer's and the API's (voxlight/camera.py DEFAULT_LIGHT)
    assert meta["camera"]["azimuth"] == 30 and meta["light"] == {"light_azimuth": 75, "light_elevation": 35}
    assert meta["window"] == {"tf_shift": 100, "tf_scale": 1.5}
    assert meta["crop"] == {"clip_min": [0, 0, 0.5], "clip_max": [1, 1, 1]}
    from voxlight.transfer import TransferFunction, preset
    assert TransferFunction.from_json(meta["tf"]) == preset("CT-Bone").windowed(100, 1.5)
    assert meta["refinement"]["converged"] is True
    assert meta["request"]["tf"] == meta["tf"] and "tf_shift" not in meta["request"]
