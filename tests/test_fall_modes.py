"""Fall modes and the numerical blow-up mark (metrics.blown_up, fall_cause, fall_mode) on
constructed states: cheap, no rollout."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from hoap2_mjx.sim import metrics as Mt

FC = Mt.FallCriteria()
UPRIGHT = dict(torso_z=jnp.float32(0.28), torso_z0=jnp.float32(0.28), torso_Rzz=jnp.float32(1.0),
               site_clear=jnp.full(13, 0.1, jnp.float32), flight_time=jnp.float32(0.0))


def _cause(finite=True, **blow):
    b = Mt.blown_up(FC, **{"joint_speed": jnp.zeros(20), "torque": jnp.zeros(20),
                           "torso_z": UPRIGHT["torso_z"], **blow})
    return int(Mt.fall_cause(FC, **{**UPRIGHT, "torso_z": blow.get("torso_z", UPRIGHT["torso_z"])},
                             finite=jnp.asarray(finite), blowup=b))


@pytest.mark.parametrize("blow", [
    {"joint_speed": jnp.zeros(20).at[3].set(-1500.0)},  # 1.5 rad per 1 ms step (servo: ~6 rad/s)
    {"torque": jnp.zeros(20).at[7].set(5e8)},  # the 5e8 N·m of an undamped fall's last steps
    {"torso_z": jnp.float32(-0.02)},  # torso through the floor
])
def test_a_non_physical_magnitude_is_a_blowup_never_a_fall(blow):
    assert _cause(**blow) == Mt.Cause.BLOWUP
    # it wins over the fall criteria it would also trip (torso below the floor is also low)
    assert _cause(**blow) != Mt.Cause.TORSO_LOW


def test_physical_states_are_not_blowups_and_nan_stays_diverged():
    # the servos' speed and the robot's weight x height; a chaotic arm swing of 100 rad/s and an
    # impact's 100 N m (measured on the unlimited plant) are motions, not blow-ups
    for speed, tau in ((6.0, 15.0), (100.0, 100.0)):
        assert _cause(joint_speed=jnp.full(20, speed), torque=jnp.full(20, tau)) == Mt.Cause.NONE
    assert _cause(finite=False, torque=jnp.zeros(20).at[0].set(1e9)) == Mt.Cause.DIVERGED
    assert not bool(Mt.blown_up(FC, joint_speed=jnp.full(20, jnp.nan), torque=jnp.zeros(20),
                                torso_z=jnp.float32(0.28)))  # NaN is `finite`'s


def test_update_acc_latches_the_blowup_and_freezes():
    acc = Mt.init_acc()
    kw = dict(dt=0.001, touched=jnp.asarray(True), foot_force=jnp.zeros(2), l_C_norm=jnp.float32(0.1))
    acc = Mt.update_acc(acc, FC, t=jnp.float32(0.9), cause_now=jnp.int32(Mt.Cause.BLOWUP), **kw)
    acc = Mt.update_acc(acc, FC, t=jnp.float32(0.901), cause_now=jnp.int32(Mt.Cause.TILT), **kw)
    assert bool(acc.fallen) and int(acc.cause) == Mt.Cause.BLOWUP
    assert float(acc.t_fall) == pytest.approx(0.9)


def _mode(cause, fallen=True, contact=True, off=False, side=False, on_obst=True, obstacle=True):
    return Mt.FallMode(int(Mt.fall_mode(
        cause=jnp.int32(cause), fallen=jnp.asarray(fallen), contact_at_fall=jnp.asarray(contact),
        off_obstacle_at_fall=jnp.asarray(off), impact_side=jnp.asarray(side),
        impact_on_obstacle=jnp.asarray(on_obst), obstacle=jnp.asarray(obstacle))))


def test_every_rollout_gets_one_fall_mode():
    F = Mt.FallMode
    assert _mode(Mt.Cause.NONE, fallen=False) == F.NONE
    assert _mode(Mt.Cause.NOT_SETTLED, fallen=False) == F.NOT_SETTLED
    assert _mode(Mt.Cause.BLOWUP, side=True) == F.BLOWUP
    assert _mode(Mt.Cause.DIVERGED, contact=False) == F.BLOWUP
    assert _mode(Mt.Cause.TILT, side=True) == F.TOE_TRIP
    assert _mode(Mt.Cause.TILT, on_obst=False) == F.STEPPED_OFF
    assert _mode(Mt.Cause.TILT, off=True) == F.STEPPED_OFF
    assert _mode(Mt.Cause.TILT, on_obst=False, obstacle=False) == F.LANDING_FALL  # flat floor
    assert _mode(Mt.Cause.FLIGHT) == F.LANDING_FALL
    assert _mode(Mt.Cause.BODY_CONTACT, contact=False, on_obst=False) == F.SWING_FALL
    assert Mt.FALL_MODE_NAMES[F.TOE_TRIP] == "toe_trip" and len(Mt.FALL_MODE_NAMES) == len(F)
    # vmapped over a batch, one code each
    codes = Mt.fall_mode(cause=jnp.array([0, 2, 7]), fallen=jnp.array([False, True, True]),
                         contact_at_fall=jnp.array([True, True, True]),
                         off_obstacle_at_fall=jnp.zeros(3, bool), impact_side=jnp.zeros(3, bool),
                         impact_on_obstacle=jnp.ones(3, bool), obstacle=jnp.ones(3, bool))
    np.testing.assert_array_equal(codes, [F.NONE, F.LANDING_FALL, F.BLOWUP])
