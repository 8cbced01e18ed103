"""What every time plot of rollout ``signals`` shares (host side: NumPy + matplotlib, no JAX).

- the detected touchdown (first sample with ``touched`` > 0.5) is a vertical dashed line;
- the RAA damper window(s) (samples with ``raa_gate`` > 0.5) are shaded;
- a simulation that diverged numerically (non-finite state, or the CoM more than
  DIVERGED_M from where it started: the physics exploded after a fall) is cut at the last
  sane sample (`cut`), and the title says so (`title`); otherwise auto-scaled axes would show
  only the blow-up.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

DIVERGED_M = 2.0  # CoM excursion (m) beyond which the samples are a numerical blow-up
DPI = 110
TD_STYLE = dict(color="k", ls="--", lw=1.0, alpha=0.8)
DAMP_STYLE = dict(color="tab:green", alpha=0.15, lw=0)



def signal_array(signals: Mapping, key: str) -> np.ndarray | None:
    v = signals.get(key)
    return None if v is None else np.asarray(v, dtype=float)


def valid_len(signals: Mapping) -> int:
    """Number of leading samples before the simulation diverged (all of them if it did not)."""
    t = signal_array(signals, "time")
    n = len(t)
    bad = np.zeros(n, dtype=bool)
    com = signal_array(signals, "com")
    if com is not None and len(com) == n:
        c = com.reshape(n, -1)
        ok0 = np.isfinite(c).all(axis=1)
        ref = c[np.argmax(ok0)] if ok0.any() else np.zeros(c.shape[1])
        with np.errstate(invalid="ignore"):
            bad |= ~ok0 | (np.linalg.norm(c - ref, axis=1) > DIVERGED_M)
    qpos = signal_array(signals, "qpos")
    if qpos is not None and len(qpos) == n:
        bad |= ~np.isfinite(qpos.reshape(n, -1)).all(axis=1)
    return int(np.argmax(bad)) if bad.any() else n


def cut(signals: Mapping) -> tuple[dict, float | None]:
    """The signals truncated to the sane samples, and the divergence time (None if none)."""
    t = np.asarray(signals["time"])
    n_all = len(t)
    n = valid_len(signals)
    out = {}
    for k, v in signals.items():
        a = np.asarray(v)
        out[k] = a[:n] if a.ndim >= 1 and len(a) == n_all else a
    t_div = float(t[n]) if n < n_all else None
    return out, t_div


def touchdown(sig: Mapping) -> float | None:
    """The latched touchdown time t_td (the metric's value), not the recording grid's sample."""
    touched = signal_array(sig, "touched")
    if touched is None or not (touched > 0.5).any():
        return None
    t_td = signal_array(sig, "t_td")
    if t_td is not None:
        return float(np.asarray(t_td, dtype=float)[np.argmax(touched > 0.5)])
    return float(np.asarray(sig["time"], dtype=float)[np.argmax(touched > 0.5)])


def gate_spans(t: np.ndarray, gate: np.ndarray | None) -> list[tuple[float, float]]:
    """Time intervals where ``gate`` > 0.5, bounded by midpoints between samples."""
    if gate is None or len(t) == 0:
        return []
    on = np.asarray(gate).reshape(len(t), -1)[:, 0] > 0.5
    if not on.any():
        return []
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    edges = np.diff(np.concatenate([[0], on.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return [(t[s] - dt / 2, t[e] + dt / 2) for s, e in zip(starts, ends)]


def decorate(axes, sig: Mapping, color=None, label_suffix: str = "", legend_items=None):
    """Touchdown line and damper shading on every axis of ``axes``."""
    t = signal_array(sig, "time")
    td = touchdown(sig)
    spans = gate_spans(t, signal_array(sig, "raa_gate"))
    td_style = dict(TD_STYLE, **({"color": color} if color else {}))
    damp_style = dict(DAMP_STYLE, **({"color": color, "alpha": 0.12} if color else {}))
    for i, ax in enumerate(np.ravel(axes)):
        first = i == 0
        if td is not None:
            ax.axvline(td, **td_style,
                       label=f"touchdown{label_suffix} ({td:.3f} s)" if first else None)
        for j, (a, b) in enumerate(spans):
            ax.axvspan(a, b, **damp_style,
                       label=f"RAA damper on{label_suffix}" if first and j == 0 else None)


def title(base: str, t_div: float | None) -> str:
    if t_div is None:
        return base
    return f"{base}\n(simulation diverged at t = {t_div:.3f} s; later samples not shown)"


def save(fig: Figure, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path


def xlim(axes, t: np.ndarray):
    if len(t) > 1:
        for ax in np.ravel(axes):
            ax.set_xlim(float(t[0]), float(t[-1]))
