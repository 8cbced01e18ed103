"""`hoap2-mjx model`: summary.json against the model, and a non-blank stand.png."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from hoap2_mjx import cli
from hoap2_mjx.outputs import render

W, H = 320, 240  # small snapshot: fast on OSMesa


def _check_summary(path):
    s = json.loads(path.read_text())
    assert s["actuated_hinges"] == 25
    assert s["dof_total"] == 31
    assert s["total_mass_kg"] == pytest.approx(7.16, abs=0.05)  # the MJCF (Webots masses)
    assert s["default_body_model"] == "authors_as_run"
    assert s["body_model_total_mass_kg"]["authors_as_run"] == pytest.approx(6.2431648, abs=1e-5)
    assert 0.24 <= s["com_height_stand_m"] <= 0.26
    assert s["n_contact_pairs"] == 12 == len(s["contact_pairs"])
    assert s["timestep_s"] == pytest.approx(0.001)
    return s


def _check_png(path, width, height):
    import matplotlib.image as mpimg

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(path)
    assert img.shape[:2] == (height, width)
    rgb = img[..., :3]
    assert rgb.std() > 0.05, "blank image"
    # the orange obstacle box is in view (R high, B low)
    orange = (rgb[..., 0] > 0.6) & (rgb[..., 2] < 0.35) & (rgb[..., 0] - rgb[..., 2] > 0.35)
    assert orange.mean() > 0.002, "obstacle not visible"


def _skip_if_unavailable(code, output):
    if code == cli.EXIT_RENDER_UNAVAILABLE:
        assert "rendering unavailable" in output and "install" in output, output
        pytest.skip(f"rendering unavailable: {output.strip().splitlines()[-1]}")


def test_model_command_cli_runner(tmp_path):
    out = tmp_path / "model"
    res = CliRunner().invoke(cli.main, ["model", "--out", str(out), "--width", str(W),
                                        "--height", str(H), "--joints", "held"])
    assert res.exception is None or isinstance(res.exception, SystemExit), res.output
    s = _check_summary(out / "summary.json")
    assert "31" in res.output and "contact pairs" in res.output
    assert all(p in res.output for p in s["contact_pairs"])
    _skip_if_unavailable(res.exit_code, res.output)
    assert res.exit_code == 0, res.output
    _check_png(out / "stand.png", W, H)


def test_model_command_python_m(tmp_path):
    out = tmp_path / "m"
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}  # gl_backend() chooses
    p = subprocess.run([sys.executable, "-m", "hoap2_mjx", "model", "--out", str(out), "--joints", "held"],
                       capture_output=True, text=True, env=env, timeout=300)
    _check_summary(out / "summary.json")
    assert "Failed to import warp" not in p.stdout
    _skip_if_unavailable(p.returncode, p.stderr)
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr and "TypeError" not in p.stderr, p.stderr
    _check_png(out / "stand.png", 640, 480)


def test_model_command_render_unavailable(tmp_path, monkeypatch):
    def unavailable(*a, **k):
        raise render.RenderUnavailable("offscreen rendering unavailable (test); install: X")

    monkeypatch.setattr(render, "snapshot", unavailable)
    out = tmp_path / "model"
    res = CliRunner().invoke(cli.main, ["model", "--out", str(out), "--joints", "held"])
    assert res.exit_code == cli.EXIT_RENDER_UNAVAILABLE
    assert "rendering unavailable" in res.output and "Traceback" not in res.output
    _check_summary(out / "summary.json")
    assert not (out / "stand.png").exists()


def test_render_helpers(tmp_path):
    from hoap2_mjx.plant import model

    m = model.load()
    q = model.index(m).stand_qpos
    try:
        frames = render.render_frames(m, np.stack([q, q]), width=64, height=48)
    except render.RenderUnavailable as exc:
        pytest.skip(str(exc))
    assert frames.shape == (2, 48, 64, 3) and frames.dtype == np.uint8
    # tracking: in the stand pose the tracked camera is the MJCF camera; moved 0.1 m, not
    q2 = q.copy()
    q2[0] += 0.1
    tracked = render.render_frames(m, np.stack([q, q2]), width=64, height=48, track=True)
    fixed = render.render_frames(m, np.stack([q, q2]), width=64, height=48, track=False)
    np.testing.assert_array_equal(tracked[0], fixed[0])
    assert np.abs(tracked[1].astype(int) - fixed[1].astype(int)).mean() > 1.0
    tiled = render.side_by_side([frames, frames[:1]], ["a", "b"])
    assert tiled.shape == (2, 48, 2 * 64 + 4, 3)
    strip = render.snapshot_strip(m, np.stack([q, q2, q]), [0.0, 0.5, 1.0], tmp_path / "s.png",
                                  n=3, width=80, height=100)
    assert strip.exists()
    gif = render.write_video(frames, tmp_path / "v.gif", fps=10)
    assert gif.suffix == ".gif" and gif.stat().st_size > 0
