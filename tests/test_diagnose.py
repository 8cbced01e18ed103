"""`tune diagnose` on the smallest tuning config (tune_smoke: the default robot, an early step
whose impact falls inside the 0.6 s training horizon; its two training scenarios, the start
schedule): the derivative through the converged solve against a least-squares slope scan, the
identities the diagnosis rests on, and its files.

Three compiled functions: the reverse-mode value-and-grad of training (on the whole training
set it is test_rollout's tuning-gradient function, which this module shares: one unit in
conftest.SHARED_UNITS, so it is traced and compiled once), the forward-mode derivative of the
truncated losses (jax.jvp) and the 13-point scan along the gradient.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import importlib

from hoap2_mjx.jobs import tune as T

D = importlib.import_module("hoap2_mjx.jobs.tune.diagnose")  # the module (the package exports the function)

# Reverse and forward mode evaluate one derivative of one float32 function in two orders of
# accumulation (seen: equal to 5 digits on tune_smoke and on a 0.9 s two-case config).
MODES_RTOL = 1e-2
# The 13 scan points are rows of one vmapped batch, and a row's last bits depend on its position
# in a small batch (docs/findings.md, "How far a map's cell can be trusted"): a loss that the
# schedule cannot move still scatters by float32 rounding over the scan (seen: slope 6.5e-8 on a
# loss of ~0.1, i.e. 1e-7 x L / 0.3 per row).
ROUNDING_SLOPE_ATOL = 1e-6


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("diagnose")
    return T.diagnose("tune_smoke", out, points=0, start=True, cases=None, log=print), out


def test_writes_the_record_and_the_figure(result):
    res, out = result
    on_disk = json.loads((out / "diagnose.json").read_text())
    assert on_disk["horizons"] == list(D.HORIZONS) and len(on_disk["points"]) == 1
    assert (out / "diagnose.png").stat().st_size > 10_000
    rec = on_disk["points"][0]
    assert rec["label"] == "start" and set(rec["batch"]) == set(D.HORIZONS)
    assert rec["cases"][0]["outcome"] in D.OUTCOMES and len(rec["cases"][0]["scan_end"]) == len(D.SCAN)


def test_nothing_the_schedule_tunes_acts_before_touchdown(result):
    """The tuned fields enter through the latched touchdown: the loss truncated at the impact
    does not depend on them: its derivative is exactly 0, its slope 0 to float32 rounding."""
    rec = result[0]["points"][0]
    for c in rec["cases"]:
        h = c["horizons"]["impact"]
        assert h["ad"] == 0.0 and abs(h["slope"]) <= ROUNDING_SLOPE_ATOL and h["consistent"], h


def test_reverse_and_forward_mode_give_one_derivative(result):
    rec = result[0]["points"][0]
    fwd, rev = rec["batch"]["end"]["ad"], rec["ad_reverse"]
    assert math.isfinite(fwd) and fwd != 0.0
    assert abs(fwd - rev) <= MODES_RTOL * abs(rev), (fwd, rev)


def test_gradient_through_the_converged_solve_is_the_slope(result):
    """The derivative along the gradient lies within 30 % or 3 standard errors of the
    least-squares slope over ±0.3 in u, with its sign (diagnose.consistent)."""
    b = result[0]["points"][0]["batch"]["end"]
    print(f"AD {b['ad']:.4g} vs slope {b['slope']:.4g} ± {b['se']:.2g}")
    assert b["consistent"], b


def test_least_squares_slope_and_its_standard_error():
    s = np.linspace(-0.3, 0.3, 13)
    rng = np.random.default_rng(0)
    y = 2.0 + 0.5 * s + rng.normal(0, 0.01, s.size)
    b, se = D.ls_slope(s, y)
    coef, cov = np.polyfit(s, y, 1, cov="unscaled")
    resid = y - np.polyval(coef, s)
    assert b == pytest.approx(coef[0], rel=1e-12)
    assert se == pytest.approx(math.sqrt(cov[0, 0] * resid @ resid / (s.size - 2)), rel=1e-9)
    y[3] = np.nan  # a non-finite point leaves the fit
    assert D.ls_slope(s, y)[0] == pytest.approx(np.polyfit(np.delete(s, 3), np.delete(y, 3), 1)[0], rel=1e-12)
    assert D.consistent(1.1, 1.0, 0.01) and not D.consistent(-1.0, 1.0, 0.01)
    assert D.consistent(0.5, 1.0, 0.2) and not D.consistent(0.5, 1.0, 0.1)
    assert D.consistent(0.0, 6e-8, 2e-8)  # both zero to the loss's float32 resolution
