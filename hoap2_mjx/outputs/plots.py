"""Paper-style figures from rollout ``signals`` (host side: NumPy + matplotlib, Agg, no JAX).

Every function takes one or more ``signals`` dicts (the decimated time series a rollout
returns; NumPy or JAX arrays with a leading time axis) and an output path, writes a PNG and
returns the path (`pathlib.Path`). Figures are built with `matplotlib.figure.Figure` (the Agg
canvas, no pyplot state), so they are safe to call from any thread and never open a window.

Every time plot carries the common decorations of `hoap2_mjx.outputs.timeplot` (touchdown line,
damper shading, the cut at a numerical divergence).

Figures (DESIGN.md §2): `angular_momentum` = Fig. 2 (system angular momentum about the CoM,
damped vs undamped); `cop_x` = Fig. 3 (whole-body and per-foot CoP x with heel/toe
boundaries); `tracking`, `torques`, `schedule` are diagnostics; `paper_figures` writes all.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from hoap2_mjx.outputs import timeplot

LOAD_N = 1.0  # total normal force (N) below which the whole-body CoP is undefined
LIFT_M = 0.003  # swing-sole rise (m) that counts as lift-off for drawing its boundaries

_AXES = "xyz"
_FOOT = ("left (stance)", "right (swing)")
_FOOT_COLOR = ("tab:blue", "tab:orange")


# ----------------------------------------------------------------------------- figures


def angular_momentum(runs: Sequence[tuple[str, Mapping]], path) -> Path:
    """Fig. 2: l_C x, y, z and its norm vs time, one colour per run (e.g. damper on/off)."""
    fig = Figure(figsize=(11, 9.5), layout="constrained")
    axes = fig.subplots(4, 1, sharex=True)
    colors = [f"C{i}" for i in range(10)]
    notes, t_end = [], 0.0
    for r, (label, sig) in enumerate(runs):
        s, t_div = timeplot.cut(sig)
        c = colors[r % len(colors)]
        t = timeplot.signal_array(s, "time")
        lc = timeplot.signal_array(s, "l_C").reshape(len(t), 3)
        for k in range(3):
            axes[k].plot(t, lc[:, k], color=c, lw=1.4, label=label)
        axes[3].plot(t, np.linalg.norm(lc, axis=1), color=c, lw=1.4, label=label)
        sfx = f" [{label}]" if len(runs) > 1 else ""
        timeplot.decorate(axes, s, color=c if len(runs) > 1 else None, label_suffix=sfx)
        if t_div is not None:
            notes.append(f"{label}: diverged at {t_div:.3f} s")
        if len(t):
            t_end = max(t_end, float(t[-1]))
    for k in range(3):
        axes[k].set_ylabel(f"$l_{{C,{_AXES[k]}}}$ (kg m²/s)")
    axes[3].set_ylabel(r"$\|l_C\|$ (kg m²/s)")
    axes[3].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.axhline(0.0, color="0.5", lw=0.6)
    if runs:
        t0 = float(np.asarray(runs[0][1]["time"])[0])
        if t_end > t0:
            for ax in axes:
                ax.set_xlim(t0, t_end)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", fontsize=8)
    title = "System angular momentum about the CoM (world frame)"
    if notes:
        title += "\n" + "\n".join(notes) + " (later samples not shown)"
    fig.suptitle(title)
    return timeplot.save(fig, path)


def cop_x(signals: Mapping, half_extent, path) -> Path:
    """Fig. 3: whole-body and per-foot CoP x vs time with each sole's heel/toe boundary.

    ``half_extent`` is the sole rectangle's (x, y) half size around the sole site
    (`ModelIndex.sole_half_extent`); feet are assumed roughly level, so heel/toe =
    foot_pos x ∓ half_x. The stance (left) foot's boundaries are drawn throughout; the swing
    (right) foot's before it lifts off (sole `LIFT_M` above its start height) and after the
    detected touchdown. The whole-body CoP is
    hidden while the total normal force is below `LOAD_N` (no support, CoP undefined).
    """
    s, t_div = timeplot.cut(signals)
    t = timeplot.signal_array(s, "time")
    n = len(t)
    hx = float(np.ravel(np.asarray(half_extent, dtype=float))[0])
    fp = timeplot.signal_array(s, "foot_pos").reshape(n, 2, 3)
    ff = timeplot.signal_array(s, "foot_force").reshape(n, 2)
    cf = timeplot.signal_array(s, "cop_feet").reshape(n, 2, 2)
    cop = timeplot.signal_array(s, "cop").reshape(n, 2)[:, 0].copy()
    cop[ff.sum(axis=1) < LOAD_N] = np.nan

    # Swing-foot boundaries: before lift-off (sole LIFT_M above its start height) and from the
    # detected touchdown on.
    show = np.ones((n, 2), dtype=bool)
    if n:
        lifted = fp[:, 1, 2] - fp[0, 1, 2] > LIFT_M
        if lifted.any():
            show[int(np.argmax(lifted)):, 1] = False
            td = timeplot.touchdown(s)
            if td is not None:
                show[t >= td, 1] = True

    fig = Figure(figsize=(9, 5.5), layout="constrained")
    ax = fig.subplots()
    # Whole body first, wide and grey, so the per-foot CoPs (equal to it in single support)
    # stay visible on top of it.
    ax.plot(t, cop, color="0.25", lw=3.2, alpha=0.55, label="CoP whole body", zorder=2)
    for f in range(2):
        c = _FOOT_COLOR[f]
        heel = np.where(show[:, f], fp[:, f, 0] - hx, np.nan)
        toe = np.where(show[:, f], fp[:, f, 0] + hx, np.nan)
        ax.fill_between(t, heel, toe, color=c, alpha=0.07, lw=0)
        ax.plot(t, heel, color=c, ls="--", lw=1.0, label=f"{_FOOT[f]} heel")
        ax.plot(t, toe, color=c, ls=":", lw=1.3, label=f"{_FOOT[f]} toe")
        ax.plot(t, cf[:, f, 0], color=c, lw=1.5, label=f"CoP {_FOOT[f]} foot", zorder=3)
    timeplot.decorate(ax, s)
    timeplot.xlim(ax, t)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("x (m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8)
    ax.set_title(timeplot.title("Centre of pressure along x (sole boundaries: heel dashed, toe dotted)",
                        t_div))
    return timeplot.save(fig, path)


def tracking(signals: Mapping, path) -> Path:
    """CoM, DCM vs desired DCM, and reference VRP: x, y, z panels."""
    s, t_div = timeplot.cut(signals)
    t = timeplot.signal_array(s, "time")
    n = len(t)
    fig = Figure(figsize=(8.5, 8.5), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    series = [("com", "CoM", dict(color="k", lw=1.6)),
              ("dcm", "DCM", dict(color="tab:red", lw=1.6)),
              ("dcm_des", "DCM desired", dict(color="tab:red", lw=1.2, ls="--")),
              ("vrp_ref", "VRP reference", dict(color="tab:purple", lw=1.2, ls=":"))]
    for key, label, style in series:
        v = timeplot.signal_array(s, key)
        if v is None:
            continue
        v = v.reshape(n, 3)
        for k in range(3):
            axes[k].plot(t, v[:, k], label=label, **style)
    for k in range(3):
        axes[k].set_ylabel(f"{_AXES[k]} (m)")
        axes[k].grid(alpha=0.3)
    axes[2].set_xlabel("time (s)")
    timeplot.decorate(axes, s)
    timeplot.xlim(axes, t)
    axes[0].legend(loc="best", fontsize=8, ncol=2)
    fig.suptitle(timeplot.title("CoM, DCM tracking and reference VRP (world frame)", t_div))
    return timeplot.save(fig, path)


def _group(name: str) -> str:
    if "leg" in name:
        return "legs"
    if "arm" in name:
        return "arms"
    return "others"


def torques(signals: Mapping, joint_names: Sequence[str], torque_limit, path) -> Path:
    """Joint torques vs time in three panels (legs / arms / others) with ±limit lines.

    Colour = joint type (same number in the name), solid = left, dashed = right.
    ``torque_limit``: a scalar or one value per joint (N m). Joints are grouped by name
    ("leg" / "arm" / anything else).
    """
    s, t_div = timeplot.cut(signals)
    t = timeplot.signal_array(s, "time")
    tau = timeplot.signal_array(s, "tau").reshape(len(t), -1)
    names = list(joint_names)
    if len(names) != tau.shape[1]:
        raise ValueError(f"{len(names)} joint names for {tau.shape[1]} torque columns")
    lim = np.broadcast_to(np.asarray(torque_limit, dtype=float), (len(names),))
    groups = ("legs", "arms", "others")
    fig = Figure(figsize=(10, 9), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    for g, ax in zip(groups, axes):
        members = [j for j, nm in enumerate(names) if _group(nm) == g]
        kinds: dict[str, int] = {}
        for j in members:
            nm = names[j]
            kind = nm[1:] if nm[:1] in "lr" and g != "others" else nm
            ci = kinds.setdefault(kind, len(kinds))
            ls = "--" if nm.startswith("r") and g != "others" else "-"
            ax.plot(t, tau[:, j], color=f"C{ci % 10}", ls=ls, lw=1.1, label=nm)
        finite = [v for v in (np.unique(lim[members]) if members else []) if np.isfinite(v)]
        for v in finite:  # no line for a joint without a motor limit
            ax.axhline(v, color="r", lw=1.0, ls="-.")
            ax.axhline(-v, color="r", lw=1.0, ls="-.")
        if finite:
            ax.plot([], [], color="r", lw=1.0, ls="-.", label="± torque limit")
        ax.set_ylabel(f"{g}: torque (N m)")
        ax.grid(alpha=0.3)
        if not members:  # e.g. no waist or neck joints in the welded structure
            ax.text(0.5, 0.5, "no joints of this group in the model", transform=ax.transAxes,
                    ha="center", va="center", color="0.4")
            continue
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=7,
                  ncol=2 if len(members) > 8 else 1)
    axes[-1].set_xlabel("time (s)")
    timeplot.decorate(axes, s)
    timeplot.xlim(axes, t)
    fig.suptitle(timeplot.title("Joint torques (solid = left, dashed = right)", t_div))
    return timeplot.save(fig, path)


def schedule(signals: Mapping, path) -> Path:
    """Gain schedule: K_X, K_oB / K_wB, and raa_gate / touched (and the left-foot share) vs time."""
    s, t_div = timeplot.cut(signals)
    t = timeplot.signal_array(s, "time")
    n = len(t)
    fig = Figure(figsize=(8.5, 7.5), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)

    def plot(ax, key, label, **style):
        v = timeplot.signal_array(s, key)
        if v is None:
            return
        v = v.reshape(n, -1)
        for c in range(v.shape[1]):
            lab = label if v.shape[1] == 1 else f"{label} {_AXES[c] if v.shape[1] == 3 else c}"
            ax.plot(t, v[:, c], label=lab, **style)

    plot(axes[0], "K_X", "$K_X$", color="k", lw=1.6)
    axes[0].set_ylabel("$K_X$ (1/s²)")
    plot(axes[1], "K_oB", r"$K_{oB}$", color="tab:blue", lw=1.6)
    plot(axes[1], "K_wB", r"$K_{\omega B}$", color="tab:orange", lw=1.6)
    axes[1].set_ylabel("upper-body gain")
    plot(axes[2], "raa_gate", "RAA damper gate", color="tab:green", lw=1.8, drawstyle="steps-mid")
    plot(axes[2], "touched", "touchdown detected", color="k", lw=1.4, ls="--",
         drawstyle="steps-mid")
    plot(axes[2], "share", "left-foot wrench share s", color="tab:purple", lw=1.0, alpha=0.8)
    axes[2].set_ylabel("flag / share (–)")
    axes[2].set_ylim(-0.08, 1.08)
    axes[2].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    timeplot.decorate(axes, s)
    timeplot.xlim(axes, t)
    for ax in axes:
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8)
    fig.suptitle(timeplot.title("Gain schedule and phase flags", t_div))
    return timeplot.save(fig, path)


def damper_diagnostics(runs: Sequence[tuple[str, Mapping]], domega_groups: Sequence[str],
                       group_limits: Mapping[str, float], path) -> Path:
    """Three panels from each run's metrics (rollout.DamperDiag): Δω at touchdown split by
    joint group (pitch y and roll x; `domega_groups`: rollout.DOMEGA_GROUPS), the ground-moment impulse over the RAA window commanded by
    DCM-GI vs realised by the contacts, and the peak torque demand per motor group vs its limit."""
    DOMEGA_GROUPS, MOTOR_GROUPS = tuple(domega_groups), tuple(group_limits)
    fig = Figure(figsize=(12, 4), layout="constrained")
    ax = fig.subplots(1, 3)
    w = 0.8 / max(len(runs), 1)
    for r, (name, m) in enumerate(runs):
        xs = np.arange(len(DOMEGA_GROUPS)) + r * w
        ax[0].bar(xs, [float(m[f"domega_td_{g}_y"]) for g in DOMEGA_GROUPS], w * 0.5, label=f"{name}: y")
        ax[0].bar(xs + w * 0.5, [float(m[f"domega_td_{g}_x"]) for g in DOMEGA_GROUPS], w * 0.5,
                  label=f"{name}: x", alpha=0.6)
        for k, (kind, hatch) in enumerate((("cmd", ""), ("real", "//"))):
            vals = [float(m[f"window_moment_{kind}_{a}"]) for a in "xyz"]
            ax[1].bar(np.arange(3) + r * w + k * w * 0.5, vals, w * 0.5, hatch=hatch,
                      label=f"{name}: {'commanded' if kind == 'cmd' else 'realised'}")
        ax[2].bar(np.arange(3) + r * w, [float(m[f"tau_peak_window_{g}"]) for g in MOTOR_GROUPS], w * 0.5,
                  label=f"{name}: in the window")
        ax[2].bar(np.arange(3) + r * w + w * 0.5, [float(m[f"tau_peak_{g}"]) for g in MOTOR_GROUPS], w * 0.5,
                  label=f"{name}: whole run", alpha=0.6)
    for i, g in enumerate(MOTOR_GROUPS):
        lim = float(group_limits.get(g, np.inf))
        if np.isfinite(lim):
            ax[2].hlines(lim, i - 0.1, i + 0.9, color="r", ls="-.", label="motor limit" if i == 0 else None)
    ax[0].set_xticks(np.arange(4) + 0.4 - w / 2, DOMEGA_GROUPS)
    ax[0].set_ylabel("Δω share at touchdown (rad/s)")
    ax[0].set_title("Δω = J_ω θ̇ by joint group")
    ax[1].set_xticks(np.arange(3) + 0.4 - w / 2, ["x", "y", "z"])
    ax[1].set_ylabel("∫ moment about the CoM dt (N m s)")
    ax[1].set_title("Ground moment in the RAA window")
    ax[2].set_xticks(np.arange(3) + 0.4 - w / 2, MOTOR_GROUPS)
    ax[2].set_ylabel("peak |τ| demand (N m)")
    ax[2].set_title("Torque demand vs limit")
    for a in ax:
        a.grid(alpha=0.3, axis="y")
        a.axhline(0, color="k", lw=0.6)
        a.legend(fontsize=7)
    fig.suptitle("Damper diagnostics")
    return timeplot.save(fig, path)


def paper_figures(runs: Sequence[tuple[str, Mapping]], half_extent, joint_names,
                  torque_limit, out_dir) -> list[Path]:
    """Write all figures into ``out_dir``: SAM over all runs, the others for the first run.

    Files: angular_momentum.png, cop_x.png, tracking.png, torques.png, schedule.png.
    """
    out = Path(out_dir)
    os.makedirs(out, exist_ok=True)
    if not runs:
        return []
    sig = runs[0][1]
    return [
        angular_momentum(runs, out / "angular_momentum.png"),
        cop_x(sig, half_extent, out / "cop_x.png"),
        tracking(sig, out / "tracking.png"),
        torques(sig, joint_names, torque_limit, out / "torques.png"),
        schedule(sig, out / "schedule.png"),
    ]
