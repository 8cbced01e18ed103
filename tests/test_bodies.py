"""Body models (plant/bodies.py) against the authors' file and MuJoCo C.

Ground truth: the numbers of shared/hoap2/authors_model.yaml (copied below with their keys:
they are the data, not results of this code) and MuJoCo C (float64) on the compiled sets.
Tolerances: the compiled inertials are float64 (MuJoCo's eigen-decomposition and back,
~1e-12); MJX runs float32, so its sums over 28 bodies carry ~1e-7 relative rounding.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from hoap2_mjx.plant import bodies as B
from hoap2_mjx.plant import dynamics as D
from hoap2_mjx.plant import mixed as X
from hoap2_mjx.plant import model
from hoap2_mjx.plant import scenario as S

# authors_model.yaml: summary.total_mass_kg; links ROOT mass, com_project_frame, inertia;
# lumped_root_check.composite_inertia_correct.value
AUTHORS_TOTAL_MASS = 6.2431648
ROOT_MASS = 2.1792978
ROOT_COM_PROJECT = np.array([-0.0673995238, 9.00177963e-05, 0.0709849953])
ROOT_INERTIA_FILE = np.array([0.0295574, 0.0456095, 0.0222955, -4.37461e-05, 0.0176377, 4.46169e-05])
ROOT_INERTIA_PHYSICAL = np.array([0.00887563, 0.0103577, 0.00772543, -9.0091e-05, 0.00195638, 7.40419e-05])
WEBOTS_TOTAL_MASS = 7.1599  # hoap2_params.yaml: "Total 7.1599 kg"

MASS_TOL = 1e-6  # kg
COM_TOL = 1e-6  # m
INERTIA_TOL = 1e-6  # kg m^2 (the YAML's values carry 6 significant digits)
F32_TOL = 2e-6  # MJX float32 against MuJoCo C float64, entries of O(0.01-1)


@pytest.fixture(scope="module")
def compiled():
    """MuJoCo's compile of every body model (MjModel per name)."""
    return {n: B.compile_set(model.spec, n) for n in B.BODY_MODELS}


def _zero_pose(m):
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[:3] = 0.0
    d.qpos[3:7] = (1, 0, 0, 0)
    mujoco.mj_kinematics(m, d)
    return d


def _trunk(m):
    """Mass, COM and 3x3 inertia about the COM of torso + pelvis + neck + head at the zero pose,
    from MuJoCo's compiled fields (body_ipos, body_iquat, body_inertia)."""
    d = _zero_pose(m)
    ms, cs, Is = [], [], []
    for name in B.TRUNK:
        b = m.body(name).id
        R = d.ximat[b].reshape(3, 3)
        ms.append(m.body_mass[b])
        cs.append(d.xipos[b])
        Is.append(R @ np.diag(m.body_inertia[b]) @ R.T)
    return B.composite(ms, cs, Is)


def test_total_masses(compiled):
    hands = 2 * B.MOVING_MIN_MASS  # the two hands at MuJoCo's minimum
    for name in ("authors", "authors_as_run"):
        assert abs(compiled[name].body_mass.sum() - AUTHORS_TOTAL_MASS) < MASS_TOL + hands
    assert abs(compiled["webots"].body_mass.sum() - WEBOTS_TOTAL_MASS) < 1e-4
    # and the table written into mjx.Model carries the same masses
    tab = B.table(model.spec)
    for k, name in enumerate(tab.names):
        np.testing.assert_allclose(tab.fields["body_mass"][k], compiled[name].body_mass, rtol=1e-6)


def test_as_run_trunk_is_the_files_root(compiled):
    M, c, I = _trunk(compiled["authors_as_run"])
    assert abs(M - ROOT_MASS) < MASS_TOL
    np.testing.assert_allclose(c, ROOT_COM_PROJECT, atol=COM_TOL)
    np.testing.assert_allclose(B.six(I), ROOT_INERTIA_FILE, atol=INERTIA_TOL)


def test_authors_trunk_is_physical(compiled):
    M, c, I = _trunk(compiled["authors"])
    assert abs(M - ROOT_MASS) < MASS_TOL
    np.testing.assert_allclose(c, ROOT_COM_PROJECT, atol=COM_TOL)
    np.testing.assert_allclose(B.six(I), ROOT_INERTIA_PHYSICAL, atol=INERTIA_TOL)
    # the slip: the file's trace is about 3.6x the physical one
    assert np.trace(B.full_inertia(ROOT_INERTIA_FILE)) / np.trace(I) == pytest.approx(3.615, abs=0.01)


def test_limb_inertials_are_the_files(compiled):
    """A leg and an arm link: the compiled COM (zero pose, project frame) and inertia."""
    data = B.authors_data()["bodies"]
    m = compiled["authors"]
    d = _zero_pose(m)
    for name in ("r_thigh", "l_shank", "r_foot", "l_lower_arm"):
        b = m.body(name).id
        R = d.ximat[b].reshape(3, 3)
        np.testing.assert_allclose(d.xipos[b], data[name]["com"], atol=COM_TOL)
        np.testing.assert_allclose(B.six(R @ np.diag(m.body_inertia[b]) @ R.T), data[name]["inertia"],
                                   atol=1e-12)
    assert m.body_mass[m.body("l_sole_plate").id] == 0.0


def test_unknown_body_model_is_named():
    with pytest.raises(ValueError, match="unknown body model 'hoap3'.*authors_as_run"):
        B.code("hoap3")


@pytest.fixture(scope="module")
def stand_states(mj_model, idx):
    rng = np.random.default_rng(3)
    qs = []
    for _ in range(3):
        q = idx.stand_qpos.copy()
        q[7:] += rng.normal(0, 0.2, q.size - 7)
        qs.append(q)
    return np.array(qs), rng.normal(0, 1.0, (3, mj_model.nv))


def test_mjx_edit_matches_mujoco_c_compile(mj_model, mx, idx, tables, compiled, stand_states):
    """bodies.apply on the MJCF's mjx.Model (one traced function for every code) against MuJoCo
    C on the compiled set: mass matrix, CoM, angular momentum matrix (centroidal)."""
    qpos, qvel = stand_states

    @jax.jit
    def f(code, qp, qv):
        m = B.apply(mx, idx.body_models, code)
        d = mjx.fwd_velocity(m, mjx.fwd_position(m, mjx.make_data(m).replace(qpos=qp, qvel=qv)))
        c = D.centroidal(m, d, idx, tables)
        return mjx.full_m(m, d), c.com, c.A_ang, c.I_C

    for k, name in enumerate(B.BODY_MODELS):
        mc = compiled[name]
        for qp, qv in zip(qpos, qvel):
            M, com, A_ang, I_C = jax.tree.map(np.asarray, f(jnp.int32(k), jnp.asarray(qp, jnp.float32),
                                                            jnp.asarray(qv, jnp.float32)))
            d = mujoco.MjData(mc)
            d.qpos[:], d.qvel[:] = qp, qv
            mujoco.mj_forward(mc, d)
            Mc = np.zeros((mc.nv, mc.nv))
            mujoco.mj_fullM(mc, d, Mc)
            np.testing.assert_allclose(M, Mc, atol=F32_TOL, err_msg=name)
            np.testing.assert_allclose(com, d.subtree_com[1], atol=F32_TOL, err_msg=name)
            A = np.zeros((3, mc.nv))
            mujoco.mj_angmomMat(mc, d, A, 1)
            np.testing.assert_allclose(A_ang, A, atol=F32_TOL, err_msg=name)
        # the edited C model (apply_mj) is the compiled one on every field the table holds
        m_edit = B.apply_mj(mj_model, idx.body_models, k)
        for field in ("body_mass", "body_ipos", "body_inertia", "body_invweight0", "dof_invweight0"):
            np.testing.assert_allclose(getattr(m_edit, field), getattr(mc, field), rtol=1e-6, atol=1e-9,
                                       err_msg=f"{name}: {field}")


def test_controller_model_nominal_keeps_the_nominal_body(mx, idx, tables, stand_states):
    """controller_model = "nominal": a heavier plant torso and another body model leave the
    controller's I_C, mixed mass matrix M_M and gravity/bias forces at the nominal body's, while
    the plant's own quantities move; "plant" gives the plant's."""
    qp = jnp.asarray(stand_states[0][0], jnp.float32)
    heel = 0.1
    nominal_sc = S.Scenario()
    varied = dataclasses.replace(nominal_sc, torso_mass_scale=1.3, body_model=float(B.code("webots")))

    def quantities(m, d):
        c = D.centroidal(m, d, idx, tables)
        ft = X.feet(m, d, idx, tables)
        mm = X.mixed(m, d, idx, c, ft)
        return c.I_C, mm.M_M, d.qfrc_bias

    @jax.jit
    def f(which_nominal: bool):
        plant = S.apply_scenario(mx, varied, idx, heel)
        d = mjx.fwd_velocity(plant, mjx.fwd_position(plant, mjx.make_data(plant).replace(qpos=qp)))
        ctrl = S.controller_model(mx, plant, varied, idx, heel, "nominal")
        mine = quantities(ctrl, S.inertial_state(ctrl, d))
        nom = S.apply_scenario(mx, nominal_sc, idx, heel)
        d_nom = mjx.fwd_velocity(nom, mjx.fwd_position(nom, mjx.make_data(nom).replace(qpos=qp)))
        return mine, quantities(nom, d_nom), quantities(plant, d)

    (mine, nominal, plant) = jax.tree.map(np.asarray, f(True))
    for a, b, name in zip(mine, nominal, ("I_C", "M_M", "qfrc_bias")):
        np.testing.assert_allclose(a, b, atol=F32_TOL, rtol=1e-5, err_msg=name)
    for a, b, name in zip(plant, nominal, ("I_C", "M_M", "qfrc_bias")):
        assert np.max(np.abs(a - b)) > 100 * F32_TOL, f"the plant's {name} should differ"
    assert S.controller_model(mx, mx, varied, idx, heel, "plant") is mx


# physics.inertial_frames and the shared stand kinematics run the operations of mjx.kinematics
# and mjx.com_pos on the same inputs: equal to float32 rounding (seen: bitwise)
REBASE_TOL = 1e-7
REBASED_FIELDS = ("qpos", "xpos", "xquat", "xmat", "xipos", "ximat", "site_xpos", "site_xmat",
                  "subtree_com", "cinert", "cdof", "cvel", "cdof_dot")


def test_stand_state_rebased_on_each_body_model_is_its_own_forward(mx, idx, stand_states):
    """The rollout traces the kinematics tree walk once (rollout.stand_kinematics, on the
    default body) and rebases it on the plant's body model and torso scale
    (physics.inertial_frames + com_pos): the fields the plan and the start read equal each body
    model's own kinematics + com_pos + com_vel at rest; and inertial_frames of a moving state
    equals mjx.kinematics on that body model."""
    from hoap2_mjx.plant import physics
    from hoap2_mjx.sim import rollout as R

    qp = jnp.asarray(stand_states[0][0], jnp.float32)

    @jax.jit
    def f(code, scale):
        sc = dataclasses.replace(S.Scenario(), body_model=code, torso_mass_scale=scale)
        plant = S.apply_scenario(mx, sc, idx, 0.1)
        rebased = R.nominal_state(plant, idx, R.stand_kinematics(mx, idx))
        d0 = mjx.make_data(plant).replace(qpos=jnp.asarray(idx.stand_qpos, jnp.float32))
        own = mjx.com_vel(plant, mjx.com_pos(plant, mjx.kinematics(plant, d0)))
        moving = mjx.kinematics(plant, mjx.make_data(plant).replace(qpos=qp))
        other = mjx.kinematics(mx, mjx.make_data(mx).replace(qpos=qp))
        return rebased, own, moving, physics.inertial_frames(plant, other)

    for name in B.BODY_MODELS:
        rebased, own, moving, frames = f(jnp.float32(B.code(name)), jnp.float32(1.3))
        for field in REBASED_FIELDS:
            np.testing.assert_allclose(np.asarray(getattr(rebased, field)), np.asarray(getattr(own, field)),
                                       rtol=0, atol=REBASE_TOL, err_msg=f"{name}: {field}")
        for field in ("xipos", "ximat"):
            np.testing.assert_allclose(np.asarray(getattr(frames, field)), np.asarray(getattr(moving, field)),
                                       rtol=0, atol=REBASE_TOL, err_msg=f"{name}: moving {field}")
        # not vacuous: the rebased CoM (body model, torso x 1.3) is not the unedited model's
        com_mx = np.asarray(R.nominal_state(mx, idx).subtree_com[1])
        assert np.abs(np.asarray(rebased.subtree_com[1]) - com_mx).max() > 1e-4, name


def test_rebasing_a_state_of_another_joint_structure_is_refused(mx, idx):
    """The stand kinematics of the 25-joint model cannot be rebased on the 20-joint one: a named
    ValueError, not a shape error inside JAX."""
    from hoap2_mjx.plant import physics
    from hoap2_mjx.sim import rollout as R

    welded = model.put(model.load("welded"))
    kin = R.stand_kinematics(mx, idx)
    with pytest.raises(ValueError, match="same joint structure"):
        R.nominal_state(welded, idx, kin)
    with pytest.raises(ValueError, match="bodies"):
        physics.inertial_frames(welded, kin.replace(xpos=kin.xpos[:-1], xquat=kin.xquat[:-1]))
