"""Figures and signal files from a synthetic rollout (no jit, no MJX step, no files from /tmp)."""

from __future__ import annotations

import json
import warnings

import matplotlib.image as mpimg
import numpy as np
import pytest
import xarray as xr

from hoap2_mjx.outputs import plots, signals_io, timeplot

JOINTS = (["body_joint_1"] + [f"lleg_joint_{i}" for i in (1, 3, 2, 4, 5, 6)]
          + [f"rleg_joint_{i}" for i in (1, 3, 2, 4, 5, 6)]
          + [f"larm_joint_{i}" for i in range(1, 6)] + [f"rarm_joint_{i}" for i in range(1, 6)]
          + ["head_joint_1", "head_joint_2"])
HALF = np.array([0.047, 0.031])


def synthetic(T: int = 120, damper: bool = True, diverge: bool = False) -> dict:
    """A signals dict with the rollout's keys and shapes: a step, touchdown at 0.76 s."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.01, 1.5, T).astype(np.float32)
    td = t >= 0.76
    gate = ((t >= 0.76) & (t < 0.79)) if damper else np.zeros(T, bool)
    swing_x = np.clip((t - 0.5) / 0.26, 0, 1) * 0.15 - 0.02
    swing_z = np.where((t > 0.5) & ~td, 0.05 * np.sin(np.pi * np.clip((t - 0.5) / 0.26, 0, 1)),
                       0.0) + 0.02 * td
    foot_pos = np.zeros((T, 2, 3))
    foot_pos[:, 0] = [-0.02, 0.04, 0.0]
    foot_pos[:, 1, 0], foot_pos[:, 1, 1], foot_pos[:, 1, 2] = swing_x, -0.04, swing_z
    force = np.stack([np.where(td, 35.0, 70.0), np.where(td | (t < 0.5), 35.0, 0.0)], 1)
    cop_feet = np.full((T, 2, 2), np.nan)
    cop_feet[:, 0, 0] = -0.02 - 0.03 * np.clip((t - 0.5) / 0.26, 0, 1) * ~td
    cop_feet[:, 0, 1] = 0.04
    cop_feet[force[:, 1] > 0, 1] = (swing_x[force[:, 1] > 0, None] + [0.0, -0.04])
    w = force / force.sum(1, keepdims=True)
    cop = np.nansum(np.nan_to_num(cop_feet) * w[:, :, None], axis=1)
    com = np.stack([0.1 * np.clip((t - 0.4) / 0.8, 0, 1) - 0.02, 0.03 * np.sin(3 * t),
                    0.247 + 0.002 * np.sin(5 * t)], 1)
    l_C = 0.05 * np.stack([np.sin(7 * t), np.cos(5 * t) * td, 0.2 * np.sin(11 * t)], 1)
    k_ob = np.where(t < 0.65, 300.0, np.where(td, np.minimum(300, 4 + 600 * (t - 0.76)), 4.0))
    sig = dict(
        time=t, qpos=rng.normal(0, 0.1, (T, 32)), com=com, com_vel=np.gradient(com, t, axis=0),
        dcm=com + 0.01, dcm_des=com + 0.012, vrp_ref=com - [0, 0, 0.24],
        l_C=l_C, delta_omega=rng.normal(0, 0.1, (T, 3)), cop=cop, cop_feet=cop_feet,
        foot_force=force, foot_pos=foot_pos, swing_des=foot_pos[:, 1] + 0.001,
        tau=3 * np.sin(np.outer(t, np.arange(1, 26))), F_ref=rng.normal(0, 10, (T, 12)),
        share=w[:, 0], K_X=np.where(gate, 1.0, 100.0), K_oB=k_ob, K_wB=k_ob / 6,
        raa_gate=gate.astype(np.float32), touched=td.astype(np.float32),
    )
    sig = {k: np.asarray(v, dtype=np.float32) for k, v in sig.items()}
    if diverge:  # a numerical blow-up after a fall: must be cut, not auto-scaled
        sig["com"][-10:] = 1e7
        sig["l_C"][-10:] = -1e7
    return sig


def check_png(path, min_px=(300, 300), max_px=(2500, 2500)):
    img = mpimg.imread(path)
    h, w = img.shape[:2]
    assert min_px[0] <= w <= max_px[0] and min_px[1] <= h <= max_px[1], (w, h)
    gray = img[..., :3].mean(axis=2)
    assert gray.std() > 0.05, "image looks blank"
    assert (gray < 0.5).mean() > 0.005, "almost nothing drawn"


@pytest.fixture(scope="module")
def runs():
    return [("damper", synthetic()), ("no damper", synthetic(damper=False, diverge=True))]


def test_angular_momentum(runs, tmp_path):
    p = plots.angular_momentum(runs, tmp_path / "am.png")
    assert p.exists()
    check_png(p)


def test_cop_x(runs, tmp_path):
    check_png(plots.cop_x(runs[0][1], HALF, tmp_path / "cop.png"))


def test_tracking_torques_schedule(runs, tmp_path):
    sig = runs[1][1]  # the diverged one
    check_png(plots.tracking(sig, tmp_path / "tr.png"))
    check_png(plots.torques(sig, JOINTS, 9.0, tmp_path / "tau.png"))
    check_png(plots.torques(sig, JOINTS, np.full(25, 9.0), tmp_path / "tau2.png"))
    check_png(plots.schedule(sig, tmp_path / "sched.png"))


def test_torques_of_the_welded_joints(runs, tmp_path):
    """The welded structure's 20 joints (no waist, wrists or neck): the "others" panel is empty
    and says so, with no legend warning."""
    welded = [n for n in JOINTS if n not in ("body_joint_1", "larm_joint_5", "rarm_joint_5",
                                             "head_joint_1", "head_joint_2")]
    sig = dict(runs[0][1], tau=runs[0][1]["tau"][:, :20])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_png(plots.torques(sig, welded, np.full(20, 9.0), tmp_path / "tau_welded.png"))


def test_paper_figures(runs, tmp_path):
    paths = plots.paper_figures(runs, HALF, JOINTS, 9.0, tmp_path / "figs")
    assert [p.name for p in paths] == ["angular_momentum.png", "cop_x.png", "tracking.png",
                                       "torques.png", "schedule.png"]
    for p in paths:
        check_png(p)


def test_divergence_cut():
    sig = synthetic(diverge=True)
    cut, t_div = timeplot.cut(sig)
    assert len(cut["time"]) == len(sig["time"]) - 10
    assert t_div == pytest.approx(float(sig["time"][-10]))
    assert timeplot.cut(synthetic())[1] is None


def test_signals_roundtrip(tmp_path):
    sig = synthetic()
    sig["touched_bool"] = sig["touched"] > 0.5
    sig["step_index"] = np.arange(len(sig["time"]), dtype=np.int64)
    sig["K_X"] = np.stack([sig["K_X"]] * 3, axis=1)  # a per-axis gain: generic dims
    metrics = dict(survived=np.bool_(True), t_td=0.76, n_steps=np.int64(1500),
                   t_fall=float("nan"), cause="none")
    attrs = dict(scenario="obstacle", seed=7, dt=np.float64(1e-3), damper=True,
                 config={"gains": {"K_X": 100.0}, "phases": [0.5, 0.8]}, note=None)
    path = signals_io.write_signals(tmp_path / "run.nc", sig, metrics, attrs,
                                    joint_names=JOINTS)
    s, m, a = signals_io.read_signals(path)
    assert list(s) == list(sig)
    for k, v in sig.items():
        assert s[k].dtype == v.dtype, k
        assert s[k].shape == v.shape, k
        np.testing.assert_array_equal(s[k], v, err_msg=k)
    assert s["touched_bool"].dtype == np.bool_
    assert m["survived"] is True and m["n_steps"] == 1500 and m["cause"] == "none"
    assert m["t_td"] == 0.76 and np.isnan(m["t_fall"])
    assert a == dict(scenario="obstacle", seed=7, dt=1e-3, damper=True,
                     config={"gains": {"K_X": 100.0}, "phases": [0.5, 0.8]}, note=None)
    assert type(a["seed"]) is int and type(a["dt"]) is float

    import xarray as xr

    with xr.open_dataset(path, engine="scipy") as ds:
        assert ds["foot_pos"].dims == ("time", "foot", "xyz")
        assert ds["cop_feet"].dims == ("time", "foot", "xy")
        assert ds["tau"].dims == ("time", "joint")
        assert list(ds["joint"].values) == JOINTS
        assert ds["K_X"].dims == ("time", "K_X_dim1")
        assert ds["touched_bool"].dtype == np.int8
        assert ds["step_index"].dtype == np.int32


def test_signals_reject_reserved(tmp_path):
    with pytest.raises(ValueError):
        signals_io.write_signals(tmp_path / "x.nc", synthetic(T=10), {}, {"metrics": 1})


def test_heldout_map_from_a_synthetic_heldout_file(tmp_path):
    """jobs.tune.figures.plot_heldout_map on a heldout.json-shaped dict: binned rates, a case without
    touchdown (NaN impact speed) left out and counted, the picture drawn."""
    from hoap2_mjx.jobs.tune.figures import plot_heldout_map

    rng = np.random.default_rng(0)
    n = 200
    h = rng.uniform(0.005, 0.04, n)
    v = 0.5 + 20 * h + rng.normal(0, 0.05, n)
    v[3] = np.nan
    before = (v < 0.9).tolist()
    after = (v < 1.1).tolist()
    held = {"n": n, "seed": 1, "duration_s": 2.5,
            "scenarios": {"obstacle_height": h.tolist()},
            "before": {"label": "base", "survival": float(np.mean(before)), "survived": before,
                       "impact_speed": v.tolist()},
            "after": {"label": "tuned", "survival": float(np.mean(after)), "survived": after,
                      "impact_speed": v.tolist()}}
    p = plot_heldout_map(held, tmp_path / "heldout_map.png")
    check_png(p, min_px=(800, 300))


def test_damper_diagnostics_figure_and_summary_block(tmp_path):
    """From a rollout's diagnostic metrics: the figure is drawn and the summary block groups
    them; an absent motor limit is written as null (JSON has no inf)."""
    import json

    from hoap2_mjx.jobs import simulate as sm
    from hoap2_mjx.plant import scenario as S

    met = {f"domega_td_{g}_{a}": 0.1 * i for i, g in enumerate(sm.DOMEGA_GROUPS) for a in "xyz"}
    met |= {f"window_moment_{k}_{a}": -0.5 for k in ("cmd", "real") for a in "xyz"}
    met |= {f"tau_peak{w}_{g}": 5.0 for w in ("", "_window") for g in sm.MOTOR_GROUPS}
    met |= {"window_time": 0.03, "window_peak_moment_cmd": 2.0, "window_peak_moment_real": 7.0}
    limits = dict(zip(S.MOTOR_GROUPS, np.asarray(S.group_torque_limits(S.Scenario(torque_limit_arms=9.0))).tolist()))
    assert limits == {"legs": np.inf, "arms": 9.0, "torso": np.inf}
    block = json.loads(json.dumps(sm.diagnostics(met, limits)))
    assert block["peak_torque_demand_Nm"]["arms"]["limit"] == 9.0
    assert block["peak_torque_demand_Nm"]["legs"]["limit"] is None
    assert block["delta_omega_at_touchdown_rad_s"]["arms"] == pytest.approx([0.3] * 3)
    path = plots.damper_diagnostics([("run", met)], sm.DOMEGA_GROUPS, limits, tmp_path / "d.png")
    assert path.stat().st_size > 10_000


def test_json_writer_is_strict_with_null_for_non_finite(tmp_path):
    """The one JSON writer: NaN/inf become null (strict JSON any tool reads), arrays become lists."""
    from hoap2_mjx.outputs.json_io import write_json

    p = write_json(tmp_path / "x.json", {"a": float("nan"), "b": [np.float32(1.5), np.inf],
                                         "c": np.arange(3), "d": {"e": -np.inf}})
    text = p.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": [1.5, None], "c": [0, 1, 2], "d": {"e": None}}
    assert not list(tmp_path.glob("*.tmp"))


def test_map_axis_labels_take_the_unit_from_the_results():
    from hoap2_mjx.outputs.maps import axis_label

    da = xr.DataArray(np.zeros((2, 2)), coords={"descent": [0.06, 0.07], "friction": [0.6, 1.0]},
                      dims=("descent", "friction"))
    da["descent"].attrs["units"] = "s"
    da["friction"].attrs["units"] = "-"
    assert axis_label(da, "descent") == "swing descent time (s)"
    assert axis_label(da, "friction") == "friction"


def test_map_rate_summary_counts_survival_and_no_fall_apart(tmp_path):
    """Survival (no fall and settled) and no-fall (the paper's count) rates per schedule, over
    the selected cells; a run that did not fall but did not settle counts for no-fall only."""
    from hoap2_mjx.outputs import maps

    # schedule x body_model x descent (x obstacle_height, so that a 2-D map can be drawn)
    surv = np.array([[[[1, 0], [0, 0]], [[1, 1], [1, 1]]], [[[1, 1], [1, 0]], [[0, 0], [0, 0]]]], np.int8)
    fell = np.array([[[[0, 0], [1, 1]], [[0, 0], [0, 0]]], [[[0, 0], [0, 1]], [[1, 1], [1, 1]]]], np.int8)
    ds = xr.Dataset({"survived": (("schedule", "body_model", "descent", "obstacle_height"), surv),
                     "fallen": (("schedule", "body_model", "descent", "obstacle_height"), fell),
                     "t_fall": (("schedule", "body_model", "descent", "obstacle_height"), np.where(fell, 1.0, np.inf)),
                     "peak_lC": (("schedule", "body_model", "descent", "obstacle_height"), np.ones(surv.shape)),
                     "impact_speed": (("schedule", "body_model", "descent", "obstacle_height"), np.ones(surv.shape))},
                    coords={"schedule": ["no_damping", "paper"], "body_model": [0.0, 1.0],
                            "descent": [0.08, 0.09], "obstacle_height": [0.01, 0.02]})
    sel = maps.parse_select(["body_model=authors_as_run"])
    s = maps.rate_summary(ds, sel)
    # cells (descent, height) on body 0: no_damping survives (.08, .01); paper all but (.09, .02)
    assert s["no_damping"] == {"cells": 4, "survival_rate": 0.25, "no_fall_rate": 0.5,
                               "vs_paper": {"rescued": 0, "broken": 2, "reference_falls": 1}}
    assert s["paper"] == {"cells": 4, "survival_rate": 0.75, "no_fall_rate": 0.75,
                          "vs_no_damping": {"rescued": 2, "broken": 0, "reference_falls": 3}}
    assert maps.rate_summary(ds)["paper"]["no_fall_rate"] == 3 / 8
    files = maps.survival_maps(ds, tmp_path, "obstacle_height", "descent", sel, fmt=("png",))
    assert json.loads((tmp_path / "summary.json").read_text())["schedules"] == s
    assert any(f.name == "summary.json" for f in files)
