"""Offscreen rendering of the HOAP-2 scene (host side: NumPy and MuJoCo C, no JAX).

Backend. MuJoCo's Python bindings choose their OpenGL backend from ``MUJOCO_GL`` when
``mujoco`` is first imported. `gl_backend()` fills it in when unset ("egl" when a GPU device
node and libEGL are present, else "osmesa") and is called when this module is imported; if
``mujoco`` was imported earlier with another choice, the bindings' GL-context module is
reloaded once so that the renderer uses the backend named here. An explicit ``MUJOCO_GL`` is
always respected. When no backend works, `RenderUnavailable` says what to install.

Camera tracking. With ``track=True`` the named camera ("side" or "front", fixed in the world in
hoap2.xml) is translated along world x by the whole-body CoM's x minus its x in the ``stand``
keyframe; orientation, field of view, y and z are those of the MJCF camera. So the standing
robot is framed exactly as in the MJCF, and a walking robot stays at the same place in the
image while the floor checker and the obstacle move past. ``track=False`` is the plain fixed
camera (used by default for snapshot strips, where the step should be visible).

Every renderer is closed explicitly (``with``), so the OSMesa context is freed before the
interpreter shuts down (a late ``__del__`` prints a TypeError from PyOpenGL at exit).
"""

from __future__ import annotations

import contextlib
import ctypes.util
import glob
import importlib
import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

_INSTALL_HINT = {
    "osmesa": "apt-get install libosmesa6 (software rendering, any machine)",
    "egl": "apt-get install libegl1 (and a GPU driver with EGL), or set MUJOCO_GL=osmesa "
           "after apt-get install libosmesa6",
    "glfw": "a display, or set MUJOCO_GL=osmesa after apt-get install libosmesa6",
}


class RenderUnavailable(RuntimeError):
    """No OpenGL backend can render here; the message says what to install."""


def _has_gpu_node() -> bool:
    return bool(glob.glob("/dev/nvidia[0-9]*") or glob.glob("/dev/dri/renderD*"))


def _has_lib(name: str) -> bool:
    return ctypes.util.find_library(name) is not None


def gl_backend() -> str:
    """The MuJoCo GL backend to use; sets ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) if unset.

    "egl" when a GPU device node and libEGL are present, else "osmesa". Must run before a
    renderer is created; this module calls it on import.
    """
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not chosen:
        chosen = "egl" if (_has_gpu_node() and _has_lib("EGL")) else "osmesa"
        os.environ["MUJOCO_GL"] = chosen
    if chosen in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
    return chosen


gl_backend()

import mujoco  # noqa: E402  (after MUJOCO_GL is set)


def _sync_gl_context() -> None:
    """Make the bindings' GLContext match MUJOCO_GL even if mujoco was imported before it."""
    from mujoco.rendering.classic import gl_context

    want = os.environ.get("MUJOCO_GL", "").strip().lower()
    if getattr(gl_context, "_MUJOCO_GL", want) != want:
        importlib.reload(gl_context)


def _unavailable(exc: BaseException) -> RenderUnavailable:
    backend = os.environ.get("MUJOCO_GL", "").strip().lower() or "glfw"
    hint = _INSTALL_HINT.get(backend, _INSTALL_HINT["osmesa"])
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return RenderUnavailable(
        f"offscreen rendering unavailable (MUJOCO_GL={backend}: {first}); install: {hint}")


@contextlib.contextmanager
def _renderer(mj_model: mujoco.MjModel, width: int, height: int) -> Iterator[mujoco.Renderer]:
    """A `mujoco.Renderer` that is always closed; GL failures become RenderUnavailable."""
    try:
        _sync_gl_context()
        r = mujoco.Renderer(mj_model, height=height, width=width)
    except ValueError:
        raise  # size larger than the model's offscreen buffer: a usage error, not GL
    except Exception as exc:  # ImportError, OSError, RuntimeError, AttributeError (no lib)
        raise _unavailable(exc) from exc
    try:
        yield r
    finally:
        r.close()


def _camera_id(mj_model: mujoco.MjModel, camera: str | int) -> int:
    if isinstance(camera, (int, np.integer)):
        return int(camera)
    cid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cid < 0:
        names = [mj_model.camera(i).name for i in range(mj_model.ncam)]
        raise ValueError(f"unknown camera {camera!r}; the model has {names}")
    return cid


def _reference_com_x(mj_model: mujoco.MjModel) -> float:
    """Whole-body CoM x in the ``stand`` keyframe (qpos0 if there is none)."""
    d = mujoco.MjData(mj_model)
    key = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_KEY, "stand")
    if key >= 0:
        mujoco.mj_resetDataKeyframe(mj_model, d, key)
    mujoco.mj_forward(mj_model, d)
    return float(d.subtree_com[0, 0])


def render_frames(mj_model: mujoco.MjModel, qpos: np.ndarray, camera: str | int = "side",
                  width: int = 640, height: int = 480, track: bool = True) -> np.ndarray:
    """Render each row of ``qpos`` (T, nq) -> uint8 frames (T, height, width, 3).

    Kinematics only (mj_forward per frame: velocities are zero). ``track`` moves the named
    camera along x with the CoM (module docstring).
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim == 1:
        qpos = qpos[None]
    if qpos.ndim != 2 or qpos.shape[1] != mj_model.nq:
        raise ValueError(f"qpos must be (T, nq={mj_model.nq}), got {qpos.shape}")
    cid = _camera_id(mj_model, camera)
    ref_x = _reference_com_x(mj_model) if track else 0.0
    d = mujoco.MjData(mj_model)
    out = np.empty((qpos.shape[0], height, width, 3), dtype=np.uint8)
    with _renderer(mj_model, width, height) as r:
        for t, q in enumerate(qpos):
            d.qpos[:] = q
            d.qvel[:] = 0.0
            mujoco.mj_forward(mj_model, d)
            if track:
                d.cam_xpos[cid, 0] += d.subtree_com[0, 0] - ref_x
            r.update_scene(d, camera=cid)
            r.render(out=out[t])
    return out


def snapshot(mj_model: mujoco.MjModel, qpos: np.ndarray, path: str | os.PathLike,
             camera: str | int = "side", width: int = 640, height: int = 480,
             track: bool = True) -> Path:
    """Render one configuration (nq,) and write it as a PNG; returns the path."""
    import matplotlib.pyplot as plt

    frame = render_frames(mj_model, np.asarray(qpos)[None], camera, width, height, track)[0]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(path, frame)
    return path


def snapshot_strip(mj_model: mujoco.MjModel, qpos_seq: np.ndarray, times: Sequence[float],
                   path: str | os.PathLike, n: int = 6, labels: bool = True,
                   camera: str | int = "side", width: int = 320, height: int = 400,
                   track: bool = False) -> Path:
    """n frames of a trajectory, evenly spaced in its index, side by side in one PNG.

    ``qpos_seq`` (T, nq) with ``times`` (T,) in seconds; each panel is labelled "t = … s"
    (the paper's Fig. 3-4 style). The camera is fixed by default so the step is visible.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    qpos_seq = np.asarray(qpos_seq)
    times = np.asarray(times, dtype=float)
    if len(times) != len(qpos_seq):
        raise ValueError(f"times ({len(times)}) and qpos_seq ({len(qpos_seq)}) differ in length")
    n = max(1, min(int(n), len(qpos_seq)))
    pick = np.unique(np.linspace(0, len(qpos_seq) - 1, n).round().astype(int))
    frames = render_frames(mj_model, qpos_seq[pick], camera, width, height, track)
    fig, axes = plt.subplots(1, len(pick), figsize=(len(pick) * width / 100, height / 100 + 0.35),
                             dpi=100, squeeze=False)
    for ax, img, t in zip(axes[0], frames, times[pick]):
        ax.imshow(img)
        ax.set_axis_off()
        if labels:
            ax.set_title(f"t = {t:.3f} s", fontsize=11)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.93 if labels else 1, wspace=0.02)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def _label(img: np.ndarray, text: str) -> np.ndarray:
    """Write ``text`` in the top-left corner of an RGB uint8 image (PIL, default font)."""
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    x0, y0, x1, y1 = draw.textbbox((6, 4), text)
    draw.rectangle((x0 - 3, y0 - 2, x1 + 3, y1 + 2), fill=(255, 255, 255))
    draw.text((6, 4), text, fill=(0, 0, 0))
    return np.asarray(im)


def side_by_side(frame_arrays: Sequence[np.ndarray], labels: Sequence[str] | None = None,
                 gap: int = 4) -> np.ndarray:
    """Tile rollouts (each (T, H, W, 3), same T and H) horizontally, each with a text label.

    Shorter rollouts are padded by repeating their last frame. Returns (T, H, sum W + gaps, 3).
    """
    if not frame_arrays:
        raise ValueError("side_by_side needs at least one frame array")
    arrays = [np.asarray(a, dtype=np.uint8) for a in frame_arrays]
    h = arrays[0].shape[1]
    if any(a.ndim != 4 or a.shape[1] != h or a.shape[3] != 3 for a in arrays):
        raise ValueError("all frame arrays must be (T, H, W, 3) with the same H")
    if labels is not None and len(labels) != len(arrays):
        raise ValueError(f"{len(labels)} labels for {len(arrays)} frame arrays")
    T = max(a.shape[0] for a in arrays)
    cols = []
    for k, a in enumerate(arrays):
        if a.shape[0] < T:
            a = np.concatenate([a, np.repeat(a[-1:], T - a.shape[0], axis=0)])
        if labels is not None:
            a = np.stack([_label(f, labels[k]) for f in a])
        cols.append(a)
        if k < len(arrays) - 1 and gap:
            cols.append(np.full((T, h, gap, 3), 255, np.uint8))
    return np.concatenate(cols, axis=2)


def write_video(frames: np.ndarray, path: str | os.PathLike, fps: float = 30.0) -> Path:
    """Write frames (T, H, W, 3) uint8 as mp4 (imageio + imageio-ffmpeg, extra "video").

    Without those packages (or an ffmpeg), writes a GIF next to ``path`` instead (PIL), prints
    a note to stderr, and returns the path actually written.
    """
    frames = np.asarray(frames, dtype=np.uint8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() != ".gif":
        try:
            import imageio.v2 as imageio
            import imageio_ffmpeg  # noqa: F401  (provides the ffmpeg binary)

            # libx264 with yuv420p needs even sizes
            h, w = frames.shape[1] - frames.shape[1] % 2, frames.shape[2] - frames.shape[2] % 2
            with imageio.get_writer(path, fps=fps, codec="libx264", quality=8,
                                    macro_block_size=1, pixelformat="yuv420p") as wr:
                for f in frames:
                    wr.append_data(f[:h, :w])
            return path
        except ImportError:
            gif = path.with_suffix(".gif")
            print(f"note: imageio-ffmpeg not installed (pip install 'hoap2-mjx[video]'); "
                  f"wrote GIF {gif} instead of {path.name}", file=sys.stderr)
            path = gif
    from PIL import Image

    ims = [Image.fromarray(f) for f in frames]
    ims[0].save(path, save_all=True, append_images=ims[1:], duration=int(round(1000 / fps)),
                loop=0, optimize=False)
    return path


__all__ = ["RenderUnavailable", "gl_backend", "render_frames", "snapshot", "snapshot_strip",
           "side_by_side", "write_video"]
