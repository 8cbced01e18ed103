"""Figures of a tuning run (host side, matplotlib Agg): learning curves, the held-out survival
map before/after, and the budget comparison of `baselines.compare`. They read plain records
(history, heldout.json, curves) and import nothing else from the package.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np


def plot_learning_curves(history: Sequence[Mapping], path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r["step"] for r in history])
    nan = lambda k: np.array([np.nan if r[k] is None else r[k] for r in history], float)
    fig, ax = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    ax[0].plot(steps, nan("loss"), "o-", ms=3)
    ax[0].set_ylabel("training loss")
    ax[1].semilogy(steps, nan("grad_norm"), "o-", ms=3)
    ax[1].set_ylabel("grad norm (before clip)")
    ax[2].plot(steps, nan("train_survival"), "o-", ms=3, label="survived (settled at the end)")
    if all("train_upright" in r for r in history):
        ax[2].plot(steps, nan("train_upright"), "s--", ms=3, label="upright (no fall in the horizon)")
    ax[2].legend(fontsize=8)
    ax[2].set_ylabel("training batch rate")
    ax[2].set_ylim(-0.05, 1.05)
    ax[2].set_xlabel("step")
    for r in history:
        if r["skipped"]:
            for a in ax:
                a.axvline(r["step"], color="r", alpha=0.3, lw=1)
    ax[0].set_title("tuning (red: skipped non-finite gradient)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_heldout_map(heldout: Mapping, path: str | Path, bins: tuple[int, int] = (7, 6)) -> Path:
    """Held-out survival maps before/after tuning (host side): survival rate binned over
    obstacle height x impact speed (an outcome, DESIGN §6.4; the same for both schedules, which
    differ only after touchdown), each case a dot (o survived, x fell: its probability over its
    replicas >= 0.5 or not), and after − before."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = 1e3 * np.asarray(heldout["scenarios"]["obstacle_height"], float)
    # per case: the survival probability over its R replicas, the mean impact speed of them
    R = int(heldout["before"].get("replicas", 1))
    speeds = np.asarray(heldout["before"]["impact_speed"], float).reshape(len(h), R)
    n_hit = np.isfinite(speeds).sum(axis=1)  # replicas with an impact (NaN: the foot never struck)
    v = np.where(n_hit > 0, np.nansum(speeds, axis=1) / np.maximum(n_hit, 1), np.nan)  # NaN: none did
    prob = {k: np.asarray(heldout[k].get("probability", heldout[k]["survived"]), float) for k in ("before", "after")}
    ok = np.isfinite(v)
    he = np.linspace(h.min(), h.max() + 1e-9, bins[0] + 1)
    ve = np.linspace(np.nanmin(v), np.nanmax(v) + 1e-9, bins[1] + 1)

    def rate(surv):
        s = np.asarray(surv, float)[ok]
        n, _, _ = np.histogram2d(h[ok], v[ok], (he, ve))
        k, _, _ = np.histogram2d(h[ok], v[ok], (he, ve), weights=s)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(n > 0, k / n, np.nan).T

    r = {k: rate(prob[k]) for k in ("before", "after")}
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.2), sharey=True)
    ext = (he[0], he[-1], ve[0], ve[-1])
    for a, k in zip(ax[:2], ("before", "after")):
        im = a.imshow(r[k], origin="lower", extent=ext, aspect="auto", vmin=0, vmax=1, cmap="viridis")
        s = prob[k] >= 0.5
        a.scatter(h[ok & s], v[ok & s], s=6, marker="o", facecolors="none", edgecolors="w", lw=0.5)
        a.scatter(h[ok & ~s], v[ok & ~s], s=6, marker="x", c="k", lw=0.5)
        a.set_title(f"{heldout[k]['label']}: survival {heldout[k]['survival']:.3f}", fontsize=9)
        a.set_xlabel("obstacle height [mm]")
    fig.colorbar(im, ax=ax[1], label="survival rate (bin)")
    im = ax[2].imshow(r["after"] - r["before"], origin="lower", extent=ext, aspect="auto", vmin=-1, vmax=1,
                      cmap="RdBu")
    fig.colorbar(im, ax=ax[2], label="after - before")
    ax[2].set_title("change in survival rate", fontsize=9)
    ax[2].set_xlabel("obstacle height [mm]")
    ax[0].set_ylabel("impact speed [m/s] (outcome)")
    fig.suptitle(f"held-out: {heldout['n']} scenarios (seed {heldout['seed']}), {heldout['duration_s']:g} s, "
                 f"tau = 0, survival probability over {R} replica(s) (o: >= 0.5); {int((~ok).sum())} without touchdown not shown", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_compare(curves: Mapping, base: float, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for m, style in (("gradient", "o-"), ("cma", "s-"), ("random", "^-")):
        pts = curves.get(m, [])
        ax.plot([p["rollouts"] for p in pts], [p["heldout_survival"] for p in pts], style, label=m)
    ax.axhline(base, color="k", ls=":", label="base schedule")
    ax.set_xlabel("rollouts spent (training horizon)")
    ax.set_ylabel("held-out survival (tau = 0)")
    ax.set_ylim(-0.05, 1.05)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_race(results: Sequence[Mapping], base: float, path: Path, title: str = "") -> Path:
    """Test survival of the validation-selected candidate vs device seconds, per method: mean
    over seeds (line) and min-max (band); the base schedule dotted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    methods = list(dict.fromkeys(r["method"] for r in results))
    for m in methods:
        runs = [r for r in results if r["method"] == m and r.get("curve")]
        if not runs:
            continue
        k = min(len(r["curve"]) for r in runs)
        x = np.mean([[p["mark_s"] for p in r["curve"][:k]] for r in runs], axis=0)
        y = np.asarray([[p["test_survival"] for p in r["curve"][:k]] for r in runs])
        (line,) = ax.plot(x, y.mean(axis=0), "o-", label=f"{m} ({len(runs)} seeds)")
        ax.fill_between(x, y.min(axis=0), y.max(axis=0), color=line.get_color(), alpha=0.2)
    ax.axhline(base, color="k", ls=":", label="base schedule")
    ax.set_xlabel("device seconds of training calls (compile excluded)")
    ax.set_ylabel("test survival (tau = 0), validation-selected")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
