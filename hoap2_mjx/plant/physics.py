"""MJX forward stages in the forms the closed loop runs them: `fwd_acceleration` without the
zero Cartesian forces, and `inertial_frames`, the part of `mjx.kinematics` a body model changes.

`fwd_acceleration`: MJX's stage of the same name adds the Cartesian forces `d.xfrc_applied` to
`qfrc_applied` through one point Jacobian per body (`mjx.xfrc_accumulate`: nbody Jacobians, a
vmap of `mjx.apply_ft`) on every step, whether or not any is applied. The rollout applies none
(its `mjx.Data` is rebuilt from the zero template of `mjx.make_data` each step and nothing
writes `xfrc_applied`), so it calls this stage instead:

    qfrc_smooth = qfrc_passive − qfrc_bias + qfrc_actuator + qfrc_applied
    qacc_smooth = M⁻¹ qfrc_smooth          (the factor of `mjx.factor_m`)

the same sum in the same order without the zero term: the same values as `mjx.fwd_acceleration`
where xfrc_applied = 0 (tests/test_dynamics.py). On a 2-core CPU (batch 64) the skipped
Jacobians were 16 % of a closed-loop tick's busy time, and the closed loop runs 1.04–1.08×
faster without them (docs/performance.md).

`inertial_frames`: a body model (plant.bodies) and the torso scale change the inertials only
(body_ipos, body_iquat, masses, inertias; not body_pos, body_quat or the joints), so the body
frames, joint axes and sites of `mjx.kinematics` are the same on every body model of one joint
structure, and only the inertial frames xipos, ximat follow the model:

    xipos_b = xpos_b + R(xquat_b) body_ipos_b,   ximat_b = R(xquat_b ⊗ body_iquat_b)

(MJX's own `local_to_global`, the line of `mjx.kinematics` that computes them). The rollout
traces the tree walk of `mjx.kinematics` once for the stand state and rebases its inertial
frames on each model (sim.rollout.nominal_state, plant.scenario.inertial_state).

`solve_m` and `local_to_global` are MJX's private helpers (`solve_m`: dense Cholesky solve or
sparse back-substitution, as the model's `opt.jacobian` decides); mujoco-mjx is pinned, and
tests/test_dynamics.py and tests/test_bodies.py fail if they move.
"""

from __future__ import annotations

import jax
from mujoco import mjx
from mujoco.mjx._src.smooth import solve_m  # private: see the module docstring
from mujoco.mjx._src.support import local_to_global  # private: see the module docstring


def fwd_acceleration(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """`mjx.fwd_acceleration` for a state with no applied Cartesian forces (d.xfrc_applied = 0)."""
    with jax.named_scope("fwd_acceleration"):
        qfrc_smooth = d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + d.qfrc_applied
        return d.replace(qfrc_smooth=qfrc_smooth, qacc_smooth=solve_m(m, d, qfrc_smooth))


def inertial_frames(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """`d` (after `mjx.kinematics` on a model of m's kinematic tree) with the inertial frames
    xipos, ximat of m's body_ipos, body_iquat: `mjx.kinematics(m, d)` without the tree walk."""
    if d.xpos.shape[-2] != m.nbody:
        raise ValueError(f"inertial_frames: the state has {d.xpos.shape[-2]} bodies, the model {m.nbody} "
                         "(a state of another joint structure?)")
    xipos, ximat = jax.vmap(local_to_global)(d.xpos, d.xquat, m.body_ipos, m.body_iquat)
    return d.replace(xipos=xipos, ximat=ximat)
