"""Sweeps: validation, one compiled function for all chunks, interrupt + resume, NaN cells, the
batch axis sharded over host devices."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from hoap2_mjx import config as C
from hoap2_mjx.outputs import maps
from hoap2_mjx.jobs import sweep

# a vmapped chunk vs the single-rollout jit: XLA fuses the float32 reductions differently; the
# stiff PDs amplify that rounding in peak torques to ~2e-4 relative over 300 steps (seen)
BATCH_VS_SINGLE_RTOL = 1e-3

TINY = {
    "name": "tiny", "base": "paper_obstacle", "chunk_size": 2, "duration": 0.3,
    "axes": {"scenario.obstacle_height": {"values": [0.0, 0.02]},
             "controller.step.descent": {"values": [0.09]}},
    "schedules": {"no_damping": {"preset": "paper_obstacle_nodamping"},
                  "paper": {"preset": "paper_obstacle"}},
}


@pytest.mark.parametrize("patch, needle", [
    ({"chunk": 3}, "unknown key 'chunk'"),
    ({"axes": {"scenario.heigth": {"values": [0.0]}}}, "unknown key 'heigth'"),
    ({"axes": {"scenario.obstacle_height": {"start": 0, "stop": 1}}}, "'axes.scenario.obstacle_height'"),
    ({"axes": {"scenario.obstacle_height": {"values": ["high"]}}}, "finite numbers"),
    ({"schedules": {"x": {"preset": "nope"}}}, "unknown preset"),
    ({"schedules": {"x": {"damper_duration": -0.1}}}, "damper_duration"),
    ({"chunk_size": 0}, "chunk_size"),
])
def test_bad_sweep_files_give_one_line_errors(patch, needle):
    with pytest.raises(C.ConfigError) as e:
        sweep.parse_sweep({**TINY, **patch}, "bad.toml")
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_packaged_default_sweep_loads():
    sw = sweep.load_sweep("default")
    assert sw.n_cells >= 32 and [n for n, _ in sw.schedules] == ["no_damping", "paper"]


@pytest.fixture(scope="module")
def tiny():
    return sweep.parse_sweep(TINY, "tiny.toml")


def test_interrupt_resume_gives_every_cell_once(tiny, tmp_path):
    out = tmp_path / "sw"
    assert sweep.run_sweep(tiny, out, max_chunks=1, progress=False) is None  # "killed"
    assert len(list((out / "chunks").glob("chunk_*.npz"))) == 1
    with pytest.raises(C.ConfigError, match="--resume"):
        sweep.run_sweep(tiny, out, progress=False)  # never silently overwrites partial work
    path = sweep.run_sweep(tiny, out, resume=True, progress=False)
    ds = sweep.open_results(out)
    assert path.exists() and ds["survived"].shape == tiny.shape
    # an uninterrupted run of the same sweep gives the same dataset
    ref = sweep.open_results(sweep.run_sweep(tiny, tmp_path / "ref", progress=False).parent)
    for v in ("survived", "t_td", "impact_speed", "peak_lC"):
        np.testing.assert_array_equal(ds[v].values, ref[v].values, err_msg=v)
    assert "fall_criteria" in ds.attrs and "git_revision" in ds.attrs
    # each process's timing.json: one write time per chunk it ran (the resumed run: the rest)
    timing = json.loads((out / "timing.json").read_text())
    assert len(timing["chunk_written_s"]) == tiny.n_chunks - 1 and timing["chunk_size"] == tiny.chunk_size
    # one compiled function served every chunk of both runs: the survival rollout (the maps' metrics)
    eng = sweep.Engine.get(tiny.base.joints)
    assert ds.attrs["outputs"] == sweep.MAP_OUTPUTS == "survival"
    assert "torque_saturation" not in ds and "cost_tilt" not in ds
    assert eng.batched(sweep.chunk_spec(tiny, eng))._cache_size() == 1


def test_sweep_cell_equals_single_simulate(tiny, tmp_path):
    from hoap2_mjx.jobs import simulate

    ds = sweep.open_results(sweep.run_sweep(tiny, tmp_path / "a", progress=False).parent)
    cfg = dataclasses.replace(tiny.base, scenario=dataclasses.replace(tiny.base.scenario, obstacle_height=0.02),
                              params=dataclasses.replace(tiny.base.params, schedule=tiny.schedules[1][1]))
    met, _ = simulate.run(cfg)
    cell = ds.sel(schedule="paper", obstacle_height=0.02, descent=0.09)
    for v in ("t_td", "impact_speed", "peak_lC_pre"):
        np.testing.assert_allclose(float(cell[v]), float(met[v]), rtol=1e-4, atol=1e-6, err_msg=v)


def test_nan_cell_is_marked_and_the_sweep_goes_on(tiny, tmp_path):
    bad = dataclasses.replace(tiny, axes=(sweep.Axis("scenario.friction", (1.0, float("nan"))),),
                              text=tiny.text + "nan")
    ds = sweep.open_results(sweep.run_sweep(bad, tmp_path / "nan", progress=False).parent)
    div = ds["diverged"].values
    assert div[:, 1].all() and not div[:, 0].any()


def test_select_parsing():
    assert maps.parse_select(["obstacle_height=0.02", "schedule=paper"]) == {"obstacle_height": 0.02,
                                                                            "schedule": "paper"}
    with pytest.raises(ValueError, match="axis=value"):
        maps.parse_select(["oops"])


def test_tuned_schedule_file_round_trips_through_simulate_and_sweep(tiny, tmp_path):
    """jobs.tune.files.write_tuned_schedule -> a run config for `simulate` and a `file =` schedule of a sweep:
    the tuned values arrive in both (config, compiled inputs, results attrs) and the sweep cell
    equals the single simulation of the tuned config."""
    import json

    from hoap2_mjx.jobs import simulate
    from hoap2_mjx.jobs import tune as T
    from hoap2_mjx.jobs.tune.files import write_tuned_schedule
    from hoap2_mjx.jobs.tune.params import init_params

    tcfg = T.parse_tune_config({"base": "paper_obstacle", "train": {"n": 1}, "heldout": {"n": 0},
                                "params": {"D_omega": [0.0, 300.0], "damper_duration": [0.005, 0.2],
                                           "K_oB_impact": [1.0, 300.0]}}, "t.toml")
    want = {"D_omega": 57.25, "damper_duration": 0.0523, "K_oB_impact": 19.1}
    sched0 = tcfg.run.params.schedule
    u = init_params(dataclasses.replace(sched0, **want), tcfg.params)
    path = write_tuned_schedule(tmp_path / "tuned_schedule.toml", tcfg, u)

    run = C.load_config(path)  # what `hoap2-mjx simulate tuned_schedule.toml` loads
    for k, v in want.items():
        assert getattr(run.params.schedule, k) == pytest.approx(v, rel=1e-5), k
    assert run.params.schedule.tau == 0.0
    # untuned fields keep the base schedule's values
    assert run.params.schedule.K_X_impact == pytest.approx(sched0.K_X_impact)

    sw = sweep.parse_sweep({**TINY, "schedules": {"paper": {"preset": "paper_obstacle"},
                                                  "tuned": {"file": str(path)}}}, "rt.toml")
    params, _ = sweep.cell_inputs(sw, np.arange(sw.n_cells))
    tuned_cells = np.unravel_index(np.arange(sw.n_cells), sw.shape)[0] == 1
    for k, v in want.items():
        np.testing.assert_allclose(np.asarray(getattr(params.schedule, k))[tuned_cells], v, rtol=1e-5, err_msg=k)
    ds = sweep.open_results(sweep.run_sweep(sw, tmp_path / "sw", progress=False).parent)
    recorded = json.loads(ds.attrs["schedules"])["tuned"]
    for k, v in want.items():
        assert recorded[k] == pytest.approx(v, rel=1e-5), k
    cfg = dataclasses.replace(run, duration=tiny.base.duration,
                              scenario=dataclasses.replace(tiny.base.scenario, obstacle_height=0.02))
    met, _ = simulate.run(cfg)
    cell = ds.sel(schedule="tuned", obstacle_height=0.02, descent=0.09)
    for v in ("t_td", "impact_speed", "peak_lC_pre"):
        np.testing.assert_allclose(float(cell[v]), float(met[v]), rtol=1e-4, atol=1e-6, err_msg=v)


def test_schedule_file_is_found_next_to_the_sweep_file(tmp_path):
    """`file = "x.toml"` in a sweep resolves next to the sweep file (any working folder);
    a missing one is a one-line error naming it."""
    (tmp_path / "sub").mkdir()
    run = C.load_config("paper_obstacle").to_dict()
    run["controller"]["schedule"] = {**run["controller"]["schedule"], "D_omega": 42.0}
    from hoap2_mjx.jobs.tune.files import toml_dumps

    (tmp_path / "sub" / "mine.toml").write_text(toml_dumps(run))
    (tmp_path / "sub" / "s.toml").write_text('base = "paper_obstacle"\n[schedules]\nmine = { file = "mine.toml" }\n')
    sw = sweep.load_sweep(tmp_path / "sub" / "s.toml")
    assert dict(sw.schedules)["mine"].D_omega == 42.0
    (tmp_path / "sub" / "t.toml").write_text('base = "paper_obstacle"\n[schedules]\nx = { file = "nope.toml" }\n')
    with pytest.raises(C.ConfigError) as e:
        sweep.load_sweep(tmp_path / "sub" / "t.toml")
    assert "nope.toml" in str(e.value) and "\n" not in str(e.value)


def test_fall_axis_is_refused_with_the_reason():
    """A `fall.*` key passed validation and then crashed in cell_inputs: the fall criteria are
    one static block of the compiled call, so an axis over them is refused, saying why."""
    with pytest.raises(C.ConfigError) as e:
        sweep.parse_sweep({**TINY, "axes": {"fall.max_tilt_deg": {"values": [30.0, 45.0]}}}, "fall.toml")
    msg = str(e.value)
    assert "fall.max_tilt_deg" in msg and "recompile" in msg and "\n" not in msg


def test_axes_with_the_same_last_key_part_get_distinct_dimensions(tmp_path):
    """controller.swing.K_p and controller.hold.K_p collided as one dimension "K_p": ambiguous
    last parts take the full key as the dimension name; each axis reaches its own leaf."""
    data = {**TINY, "axes": {"controller.swing.K_p": {"values": [900.0, 1000.0]},
                             "controller.hold.K_p": {"values": [300.0, 400.0, 500.0]}}}
    sw = sweep.parse_sweep(data, "kp.toml")
    names = [a.name for a in sw.axes]
    assert names == ["controller.swing.K_p", "controller.hold.K_p"]
    params, _ = sweep.cell_inputs(sw, np.arange(sw.n_cells))
    multi = np.unravel_index(np.arange(sw.n_cells), sw.shape)
    np.testing.assert_array_equal(np.asarray(params.swing.K_p), np.float32([900.0, 1000.0])[multi[1]])
    np.testing.assert_array_equal(np.asarray(params.hold.K_p), np.float32([300.0, 400.0, 500.0])[multi[2]])


def test_replay_cell_is_the_sweep_cell(tmp_path):
    """render/replay pick single cells of a finished sweep through the same cases: the run
    config of a selected cell holds that cell's axis values and schedule (no compile here)."""
    from hoap2_mjx.jobs import replay

    data = {**TINY, "axes": {"controller.swing.K_p": {"values": [900.0, 1000.0]},
                             "controller.hold.K_p": {"values": [300.0, 400.0]}}}
    (tmp_path / "sweep.toml").write_text(
        'name = "kp"\nbase = "paper_obstacle"\nchunk_size = 2\nduration = 0.3\n'
        '[axes]\n"controller.swing.K_p" = [900.0, 1000.0]\n"controller.hold.K_p" = [300.0, 400.0]\n'
        '[schedules]\nno_damping = { preset = "paper_obstacle_nodamping" }\npaper = { preset = "paper_obstacle" }\n')
    sel = {"controller.swing.K_p": 1000.0, "controller.hold.K_p": 300.0, "schedule": "paper"}
    [(label, cfg)] = replay.cell_configs(tmp_path, sel)
    assert cfg.params.swing.K_p == 1000.0 and cfg.params.hold.K_p == 300.0, label
    want = dataclasses.asdict(sweep.parse_sweep(data, "kp.toml").schedules[1][1])
    assert dataclasses.asdict(cfg.params.schedule) == pytest.approx(want, rel=1e-6)  # float32 cells
    with pytest.raises(ValueError, match="missing: controller.hold.K_p"):
        replay.cell_configs(tmp_path, {"controller.swing.K_p": 1000.0})


def test_torque_limit_axis_compiles_once_and_limits_each_cell(tiny, tmp_path):
    """A plant motor limit is data: one compiled function for every cell (the tiny sweep's own,
    with every metric: outputs="full"), each cell gets its own limit ("none" = no limit), and the
    clip acts at that limit."""
    sw = sweep.parse_sweep({**TINY, "axes": {"scenario.torque_limit": {"values": [1.0, "none"]}},
                            "schedules": {"paper": {"preset": "paper_obstacle"}}}, "lim.toml")
    _, scen = sweep.cell_inputs(sw, np.arange(sw.n_cells))
    np.testing.assert_array_equal(scen.torque_limit, [1.0, np.inf])
    ds = sweep.open_results(sweep.run_sweep(sw, tmp_path / "lim", progress=False, outputs="full").parent)
    sat = ds["torque_saturation"].sel(schedule="paper").values
    assert sat[0] > 0 and sat[1] == 0  # standing needs > 1 N m somewhere; nothing caps "none"
    assert float(ds["tau_peak_legs"].sel(schedule="paper", torque_limit=np.inf)) > 1.0
    eng = sweep.Engine.get(tiny.base.joints)
    assert eng.batched(sweep.chunk_spec(tiny, eng, "full"))._cache_size() == 1


# The sweep's batch axis sharded over 2 forced host devices (a subprocess: the device count is
# fixed at JAX's start) against this process's single device. The sweep has the torque-limit
# test's chunk size, duration and outputs, so the single-device reference reuses that test's
# compiled chunk function here; only the sharded program compiles anew.
SHARD = {"name": "shard", "base": "paper_obstacle", "chunk_size": 2, "duration": 0.3,
         "axes": {"scenario.obstacle_height": {"values": [0.0, 0.01, 0.02, 0.03]}},
         "schedules": {"no_damping": {"preset": "paper_obstacle_nodamping"}, "paper": {"preset": "paper_obstacle"}}}
SHARD_SCRIPT = """
import json, sys
import jax
from hoap2_mjx.jobs import sweep
sw = sweep.parse_sweep(json.loads(sys.argv[2]), "shard.toml")
ds = sweep.open_results(sweep.run_sweep(sw, sys.argv[1], progress=False, outputs="full").parent)
print(json.dumps({"devices": jax.local_device_count(), "peak_lC_pre": ds["peak_lC_pre"].values.tolist(),
                  "dcm_err": ds["cost_dcm_err"].values.tolist()}))
"""


def test_two_host_devices_match_one(tmp_path):
    import json
    import os
    import subprocess
    import sys

    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", SHARD_SCRIPT, str(tmp_path / "two"), json.dumps(SHARD)], env=env,
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    two = json.loads(out.stdout.strip().splitlines()[-1])
    one = sweep.open_results(sweep.run_sweep(sweep.parse_sweep(SHARD, "shard.toml"), tmp_path / "one",
                                             progress=False, outputs="full").parent)
    assert two["devices"] == 2
    np.testing.assert_allclose(two["peak_lC_pre"], one["peak_lC_pre"].values, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(two["dcm_err"], one["cost_dcm_err"].values, rtol=1e-4, atol=1e-9)


def test_fidelity_study_runs_variants_in_one_compilation_and_matches_simulate(tiny, tmp_path):
    """Data variants share the sweep's compiled function (same spec, the survival rollout, and
    chunk size); a study cell equals `simulate.run` of the variant's config; an interrupted study
    resumes."""
    from hoap2_mjx.jobs import fidelity, simulate

    study = fidelity.parse_study({
        "base": "paper_obstacle", "duration": 0.3, "chunk_size": 2, "descent": {"values": [0.09]},
        "variants": {"default": {}, "limit_1Nm": {"scenario.torque_limit": 1.0}}}, "fid.toml")
    table = fidelity.run_study(study, tmp_path / "fid", progress=False, log=lambda m: None)
    assert table["compilations"] == 1 and [r["variant"] for r in table["variants"]] == ["default", "limit_1Nm"]
    assert (tmp_path / "fid" / "fidelity.md").read_text().count("| limit_1Nm |") == 1
    res = fidelity.run_study(study, tmp_path / "fid", resume=True, progress=False, log=lambda m: None)
    assert res["variants"] == table["variants"]  # resumed from the saved group, same numbers
    import json
    saved = json.loads(next((tmp_path / "fid" / "groups").glob("*.json")).read_text())
    v = study.variants[0]  # (the 1 N m robot is chaotic: rounding moves its trajectory)
    cfg = dataclasses.replace(v.cfg, params=dataclasses.replace(
        v.cfg.params, schedule=C.PRESETS["paper_obstacle"](),
        step=dataclasses.replace(v.cfg.params.step, descent=0.09)))
    met, _ = simulate.run(cfg)  # cell 2: the paper's point with the damper
    for k in ("peak_lC_pre", "final_com_speed", "final_dcm_margin"):
        np.testing.assert_allclose(saved["default"][k][2], float(met[k]), rtol=BATCH_VS_SINGLE_RTOL,
                                   atol=1e-6, err_msg=k)
    assert "tau_peak_legs" not in saved["default"]  # the survival rollout's metrics only
    # the 1 N m limit reached the plant: every cell moves differently (same schedules, same cells)
    assert np.all(np.asarray(saved["default"]["peak_lC_pre"]) != np.asarray(saved["limit_1Nm"]["peak_lC_pre"]))
    eng = sweep.Engine.get(tiny.base.joints)
    assert eng.batched(sweep.chunk_spec(tiny, eng))._cache_size() == 1
    with pytest.raises(C.ConfigError, match="unknown key 'scenario.nope'"):
        fidelity.parse_study({"variants": {"x": {"scenario.nope": 1.0}}}, "bad.toml")


def test_map_chunks_queues_the_next_chunk_before_yielding_and_gives_the_same_results():
    """With run.dispatch, chunk k + 1 is built and queued before chunk k is yielded; the chunks,
    their ids (padding dropped) and their values equal the unpipelined loop's."""
    import jax.numpy as jnp

    from hoap2_mjx.sim import batch

    events = []

    def inputs(ids):
        events.append(("inputs", int(ids[0])))
        return (np.asarray(ids, np.float32),), None

    def dispatch(x, _):
        events.append(("dispatch", int(x[0][0])))
        return {"y": jnp.asarray(x[0]) * 2.0}

    def plain(x, _):
        return {"y": np.asarray(x[0]) * 2.0}

    class Run:
        __call__ = staticmethod(plain)

    run = Run()
    run.dispatch = dispatch
    n, chunk = 7, 3  # three chunks, the last padded with two copies of case 6
    got = []
    for k, ids, met in batch.map_chunks(run, inputs, n, chunk):
        events.append(("yield", k))
        got.append((k, ids.tolist(), np.asarray(met["y"]).tolist()))
    ref = [(k, ids.tolist(), np.asarray(m["y"]).tolist()) for k, ids, m in batch.map_chunks(plain, inputs, n, chunk)]
    assert got == ref == [(0, [0, 1, 2], [0.0, 2.0, 4.0]), (1, [3, 4, 5], [6.0, 8.0, 10.0]), (2, [6], [12.0])]
    order = [e for e in events if e[0] != "inputs"][:6]
    assert order == [("dispatch", 0), ("dispatch", 3), ("yield", 0), ("dispatch", 6), ("yield", 1), ("yield", 2)]


def test_chunk_timing_counts_the_steps_of_the_chunks_after_the_first():
    t = sweep.chunk_timing([10.0, 12.0, 14.0], chunk_size=100, steps=50)
    assert t["first_chunk_s"] == 10.0
    assert t["steps_per_s_after_first"] == pytest.approx(2 * 100 * 50 / 4.0, rel=1e-12)
    assert t["steps_per_s"] == pytest.approx(3 * 100 * 50 / 14.0, rel=1e-12)  # the whole process
    assert t["chunk_intervals_s"] == [2.0, 2.0]
    one = sweep.chunk_timing([3.0], 100, 50)
    assert "steps_per_s_after_first" not in one and one["chunk_intervals_s"] == []
    assert one["steps_per_s"] == pytest.approx(100 * 50 / 3.0, rel=1e-12)


def test_default_chunk_size_is_the_devices_and_pads_little():
    from hoap2_mjx.config.sweep import DEFAULT_CHUNK, default_chunk_size

    assert default_chunk_size(10, "cpu", 1) == DEFAULT_CHUNK["cpu"] == 64
    assert default_chunk_size(5000, "cpu", 1) == 64
    assert default_chunk_size(7 * 32768, "gpu", 1) == DEFAULT_CHUNK["gpu"] == 32768  # 7 full chunks
    assert default_chunk_size(200_000, "gpu", 1) == 28608  # 7 chunks, 256 padded (not 29,376)
    assert default_chunk_size(163_200, "gpu", 1) == 32640  # 5 chunks, 0 padded rollouts (not 1,440)
    assert default_chunk_size(81_600, "gpu", 1) == 27200   # 3 chunks, none padded (not 16,704)
    assert default_chunk_size(100, "gpu", 1) == 128        # 100 rounded up to 64s, not 32 k
    assert default_chunk_size(100, "gpu", 3) == 129        # and a multiple of the devices
    spec = sweep.parse_sweep({k: v for k, v in TINY.items() if k != "chunk_size"}, "nochunk.toml")
    assert spec.chunk_size == default_chunk_size(spec.n_rollouts)


def test_resume_with_another_chunk_size_is_refused_with_the_reason(tmp_path):
    """A sweep resumed with another chunk size (a file without one, moved to another device)
    would write chunks of another layout: refused, naming both sizes, before anything runs."""
    import json

    spec = sweep.parse_sweep(TINY, "tiny.toml")
    out = tmp_path / "s"
    (out / "chunks").mkdir(parents=True)
    (out / "sweep.json").write_text(json.dumps({"digest": spec.digest(), "chunk_size": 64, "outputs": "survival"}))
    (out / "chunks" / "chunk_000000.npz").write_bytes(b"")
    with pytest.raises(C.ConfigError, match="chunk_size = 64, not 2"):
        sweep.run_sweep(spec, out, resume=True, progress=False)
