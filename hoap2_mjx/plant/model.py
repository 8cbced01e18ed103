"""The HOAP-2 scene: loading, and every name resolved once into index arrays.

Jitted code never looks up a string: it receives a `ModelIndex` of NumPy integer arrays
(static metadata, resolved here in Python). Joint order in qpos/qvel follows the MJCF tree:
waist, left leg (hip yaw, pitch, roll, knee, ankle pitch, roll), right leg, left arm
(shoulder pitch, roll, twist, elbow, wrist), right arm, neck yaw, neck pitch. The "welded"
joint structure (`load(joints="welded")`, the authors' 20 joints) drops the waist, the wrists and
the neck from that order; everything downstream reads the joint count from the `ModelIndex`.
"""

from __future__ import annotations

import dataclasses
import functools
from importlib import resources

import mujoco
import numpy as np
from mujoco import mjx

from hoap2_mjx.plant import bodies

ASSET = "hoap2.xml"
LEFT, RIGHT = 0, 1  # foot order everywhere: (left = stance, right = swing)

LEG_JOINTS = (
    tuple(f"lleg_joint_{i}" for i in (1, 3, 2, 4, 5, 6)),
    tuple(f"rleg_joint_{i}" for i in (1, 3, 2, 4, 5, 6)),
)
# The RAA acts through shoulders and elbows, as in the lab's 20-DoF model (REFERENCE §11).
ARM_JOINTS = tuple(f"{s}arm_joint_{i}" for s in "lr" for i in (1, 2, 3, 4))
# Joints the lab's 20-DoF model does not have: held by a top-priority joint PD (DESIGN §6.8),
# or welded (the structure `joints = "welded"`: the authors' 20 joints).
HELD_JOINTS = ("body_joint_1", "larm_joint_5", "rarm_joint_5", "head_joint_1", "head_joint_2")
# The joint structures (static: nv changes). "held": the MJCF's 25 hinges, the five above
# PD-held by the controller; "welded": those five and their motors deleted, their bodies rigidly
# attached to the parent at the `stand` keyframe's angle (0 for all five, checked in `spec`).
JOINT_STRUCTURES = ("held", "welded")
# The one default joint structure of every run, engine, rollout spec and command: the authors'
# 20 joints, as the paper's robot. The MJCF file itself has all 25 hinges (MJCF_JOINTS): that
# is what `spec`, `load` and `put` read when no structure is named (the file as written).
DEFAULT_JOINTS = "welded"
MJCF_JOINTS = "held"
FALL_SITES = (
    "fall_torso_fl_lo", "fall_torso_fr_lo", "fall_torso_fl_hi", "fall_torso_fr_hi",
    "fall_torso_bl_lo", "fall_torso_br_lo", "fall_torso_bl_hi", "fall_torso_br_hi",
    "fall_l_knee", "fall_r_knee", "fall_l_hand", "fall_r_hand", "fall_head",
)
# Clearance radius of each fall site (m): the knee cylinder (0.022) and head sphere (0.038)
# are sensed at their centres; corners and hand tips are points.
FALL_SITE_RADIUS = (0.0,) * 8 + (0.022, 0.022, 0.0, 0.0, 0.038)


def asset_path() -> str:
    return str(resources.files("hoap2_mjx") / "assets" / ASSET)


def check_joints(joints: str) -> str:
    if joints not in JOINT_STRUCTURES:
        raise ValueError(f"unknown joint structure {joints!r}; choose one of {', '.join(JOINT_STRUCTURES)}")
    return joints


def spec(joints: str = MJCF_JOINTS) -> mujoco.MjSpec:
    """A fresh `mujoco.MjSpec` of the scene (to edit and compile) with the joint structure
    `joints` (JOINT_STRUCTURES). "welded" deletes the HELD_JOINTS and their motors: each of their
    bodies stays, attached rigidly to its parent where the joint's zero angle put it (the joint's
    ref is 0, so MuJoCo's zero pose), which is the `stand` keyframe's angle: checked here, so
    welding moves nothing at the stand pose. The keyframe's qpos loses those entries."""
    s = mujoco.MjSpec.from_file(asset_path())
    if check_joints(joints) == "held":
        return s
    m0 = s.compile()
    key = m0.key("stand").id
    drop = []
    for n in HELD_JOINTS:
        j = m0.joint(n)
        if j.type[0] != mujoco.mjtJoint.mjJNT_HINGE or j.qpos0[0] != 0.0:
            raise ValueError(f"cannot weld {n}: not a hinge with ref 0")
        adr = int(j.qposadr[0])
        for k in range(m0.nkey):
            if m0.key_qpos[k, adr] != m0.qpos0[adr]:
                raise ValueError(f"cannot weld {n}: keyframe {m0.key(k).name!r} sets it to "
                                 f"{m0.key_qpos[k, adr]}, not its zero angle")
        drop.append(adr)
    keep_q = np.setdiff1d(np.arange(m0.nq), drop)
    keep_v = np.setdiff1d(np.arange(m0.nv), [m0.joint(n).dofadr[0] for n in HELD_JOINTS])
    keep_u = [i for i in range(m0.nu) if m0.actuator(i).name not in HELD_JOINTS]
    for n in HELD_JOINTS:
        s.delete(s.actuator(n))
        s.delete(s.joint(n))
    for k in s.keys:  # an unset keyframe vector is empty (MuJoCo's defaults then)
        k.qpos = np.asarray(k.qpos)[keep_q] if len(k.qpos) else k.qpos
        k.qvel = np.asarray(k.qvel)[keep_v] if len(k.qvel) else k.qvel
        k.ctrl = np.asarray(k.ctrl)[keep_u] if len(k.ctrl) else k.ctrl
    return s


def load(joints: str = MJCF_JOINTS) -> mujoco.MjModel:
    """The `mujoco.MjModel` of the scene (HOAP-2 + floor + obstacle) with the joint structure
    `joints` ("held": the MJCF as written; "welded": see `spec`)."""
    if check_joints(joints) == "held":
        return mujoco.MjModel.from_xml_path(asset_path())
    return spec(joints).compile()


def joints_of(m: mujoco.MjModel) -> str:
    """The joint structure of a compiled scene: "held" when it has the HELD_JOINTS, "welded"
    when it has none of them."""
    have = [n for n in HELD_JOINTS if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) >= 0]
    if len(have) == len(HELD_JOINTS):
        return "held"
    if not have:
        return "welded"
    raise ValueError(f"the model has {have} of the joints {HELD_JOINTS}: neither structure")


def put(mj_model: mujoco.MjModel | None = None) -> mjx.Model:
    """The MJX model with the JAX implementation (differentiable); None: `load()`, the MJCF as
    written (MJCF_JOINTS)."""
    return mjx.put_model(load() if mj_model is None else mj_model, impl="jax")


@dataclasses.dataclass(frozen=True)
class ModelIndex:
    """Static index arrays into the HOAP-2 model (NumPy, resolved once). n = the number of
    hinges: 25 for the "held" structure, 20 for "welded" (JOINT_STRUCTURES)."""

    joints: str  # the joint structure (JOINT_STRUCTURES)
    nq: int
    nv: int
    nu: int
    torso_body: int
    foot_body: np.ndarray  # (2,) left, right foot (ankle-roll) bodies
    sole_site: np.ndarray  # (2,) sole-centre sites (on the sole plane)
    sole_geoms: np.ndarray  # (2, 4) sphere geoms of each sole
    floor_geom: int
    obstacle_geom: int
    landing_floor_geom: int  # the right sole's floor (lowered for a step down: plant.scenario)
    pair_foot: np.ndarray  # (npair,) which foot each contact pair belongs to
    pair_obstacle: np.ndarray  # (npair,) bool: the pair is with the obstacle
    fall_site: np.ndarray  # (k,)
    fall_radius: np.ndarray  # (k,)
    joint_qadr: np.ndarray  # (n,) qpos address of each hinge
    joint_dadr: np.ndarray  # (n,) dof address of each hinge
    leg_joints: np.ndarray  # (2, 6) joint numbers (0..n-1) of the legs
    arm_joints: np.ndarray  # (8,)
    held_joints: np.ndarray  # (5,) held, (0,) welded: the joints the controller PD-holds
    joint_range: np.ndarray  # (n, 2)
    torque_limit: np.ndarray  # (n,) the MJCF's ctrlrange (Webots placeholder; plant: scenario)
    joint_group: np.ndarray  # (n,) 0 = legs, 1 = arms (shoulders, elbows, wrists), 2 = torso (waist, neck)
    sole_half_extent: np.ndarray  # (2,) x, y half-size of the sphere-grid rectangle, centred on the sole site
    stand_qpos: np.ndarray  # (nq,)
    # the inertial sets a scenario's `body_model` picks (bodies.BODY_MODELS), stacked per field
    body_models: bodies.BodyModelTable = dataclasses.field(default=None, repr=False)


def index(m: mujoco.MjModel, spec_factory=None) -> ModelIndex:
    """Resolve every name the controller and the metrics need; compile the body models from
    `spec_factory` (default: `spec` of the packaged MJCF with `m`'s joint structure), which must
    describe the same tree as `m`."""
    joints = joints_of(m)
    jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
    hinge_names = [m.joint(j).name for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    jnum = {n: k for k, n in enumerate(hinge_names)}
    # actuator k drives hinge k (ctrl = the controller's τ in joint order; scenario limits rely on it)
    act_joint = [m.joint(int(m.actuator_trnid[k, 0])).name for k in range(m.nu)]
    if act_joint != hinge_names:
        raise ValueError(f"actuator k must drive hinge k: actuators {act_joint}, hinges {hinge_names}")
    missing = [n for n in (*LEG_JOINTS[0], *LEG_JOINTS[1], *ARM_JOINTS) if n not in jnum]
    if missing:
        raise ValueError(f"the model lacks the controller's joints {missing}")
    geom = lambda n: m.geom(n).id
    sole_geoms = np.array([[geom(f"{s}_sole_{c}") for c in ("hl", "hr", "tl", "tr")] for s in "lr"])
    pair_foot = np.array([0 if g in sole_geoms[0] else 1 for g in m.pair_geom2])
    pair_obstacle = np.array(m.pair_geom1 == geom("obstacle"))
    foot_geom_pos = m.geom_pos[sole_geoms[0]]  # in the sole-plate frame, centred on the sole site
    half = np.abs(foot_geom_pos[:, :2]).max(0)
    key = m.key("stand").id
    return ModelIndex(
        joints=joints,
        nq=m.nq,
        nv=m.nv,
        nu=m.nu,
        torso_body=m.body("torso").id,
        foot_body=np.array([m.body("l_foot").id, m.body("r_foot").id]),
        sole_site=np.array([m.site("l_sole").id, m.site("r_sole").id]),
        sole_geoms=sole_geoms,
        floor_geom=geom("floor"),
        obstacle_geom=geom("obstacle"),
        landing_floor_geom=geom("landing_floor"),
        pair_foot=pair_foot,
        pair_obstacle=pair_obstacle,
        fall_site=np.array([m.site(n).id for n in FALL_SITES]),
        fall_radius=np.array(FALL_SITE_RADIUS),
        joint_qadr=np.array([m.jnt_qposadr[jid(n)] for n in hinge_names]),
        joint_dadr=np.array([m.jnt_dofadr[jid(n)] for n in hinge_names]),
        leg_joints=np.array([[jnum[n] for n in side] for side in LEG_JOINTS]),
        arm_joints=np.array([jnum[n] for n in ARM_JOINTS]),
        held_joints=np.array([jnum[n] for n in HELD_JOINTS if n in jnum], dtype=int),
        joint_range=np.array([m.jnt_range[jid(n)] for n in hinge_names]),
        torque_limit=np.abs(m.actuator_ctrlrange[:, 1]).copy(),
        joint_group=np.array([0 if n.startswith(("lleg", "rleg")) else 1 if "arm" in n else 2
                              for n in hinge_names]),
        sole_half_extent=half,
        stand_qpos=m.key_qpos[key].copy(),
        body_models=_body_models(m, spec_factory or functools.partial(spec, joints=joints)),
    )


def _body_models(m: mujoco.MjModel, spec_factory) -> bodies.BodyModelTable:
    tab = bodies.table(spec_factory)
    # every tabled field must have the model's shape (bodies, dofs, actuators: the same tree)
    bad = [f"{k} {arr.shape[1:]} vs {np.shape(getattr(m, k))}" for k, arr in tab.fields.items()
           if not k.startswith("stat.") and hasattr(m, k) and arr.shape[1:] != np.shape(getattr(m, k))]
    if bad:
        raise ValueError(f"the body models were compiled for another tree than the model's "
                         f"({'; '.join(bad)}): pass the spec of this model (spec_factory)")
    return tab


def summary(m: mujoco.MjModel) -> dict:
    """Facts printed by `hoap2-mjx model` and written to summary.json."""
    idx = index(m)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    mujoco.mj_forward(m, d)
    pairs = [
        f"{mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g1)}-{mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g2)}"
        for g1, g2 in zip(m.pair_geom1, m.pair_geom2)
    ]
    return {
        "model": "Fujitsu HOAP-2 (Webots skeleton; inertials: the body models, see plant/bodies.py)",
        "dof_total": int(m.nv),
        "actuated_hinges": int(m.nu),
        "joints": idx.joints,
        "free_base": "torso",
        "total_mass_kg": float(m.body_mass[1:].sum()),  # the MJCF's own inertials ("webots")
        "default_body_model": bodies.DEFAULT_BODY_MODEL,
        "body_model_total_mass_kg": {n: float(idx.body_models.fields["body_mass"][k].sum())
                                     for k, n in enumerate(idx.body_models.names)},
        "com_height_stand_m": float(d.subtree_com[idx.torso_body][2]),
        "sole_support_rectangle_m": [float(2 * h) for h in idx.sole_half_extent],
        "sole_spheres_per_foot": int(idx.sole_geoms.shape[1]),
        "timestep_s": float(m.opt.timestep),
        "solver": {"type": "Newton", "iterations": int(m.opt.iterations),
                   "ls_iterations": int(m.opt.ls_iterations), "cone": "pyramidal"},
        "armature_kg_m2": float(m.dof_armature[6]),
        "torque_limit_Nm": float(idx.torque_limit.max()),
        "contact_pairs": pairs,
        "n_contact_pairs": len(pairs),
    }
