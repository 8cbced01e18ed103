"""Controller parameters (float pytrees: grad / vmap / optax apply) and static options."""

from __future__ import annotations

import dataclasses

import jax

from hoap2_mjx.fields import documented
from hoap2_mjx.controller.schedule import GainSchedule
from hoap2_mjx.controller.tasks import SOLVERS
from hoap2_mjx.plant.fused import KERNEL_CHOICES


def _pytree(cls):
    return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))


@_pytree
class StepParams:
    """The single fast step (paper §5.1, DESIGN §2, §6.1). Right foot swings, left stands.

    t_start [s]: step start; duration [s]: T_step; length [m]: along +x; apex [m]: swing
    height above the start; descent [s]: duration of the downward quintic (rise = duration −
    descent); com_shift_x, com_shift_y [m]: CoM pre-shift (quintic over [t_shift_start,
    t_start]) so that eq. 14's r_vrp_init lies well inside the stance sole.

    Pre-shift (DESIGN §6.1, measured in this replica): with no shift r_vrp_init is 7.5 mm outside
    the stance sole's inner edge (y); during the swing descent the swing leg's reaction asks the
    stance CoP for ~29 mm behind the VRP (x). With (0.02, 0.02) r_vrp_init,y = 23 mm (15 mm
    inside the inner edge) and r_vrp_init,x = 7 mm ahead of the sole centre, leaving room for the
    heel-ward swing reaction; with no x shift the paper's 0.09 s descent tips the stance foot
    over its heel-inner corner (tested: flat step falls; with the shift it survives).
    """

    t_start: float = documented(0.5, 's', 'step start')
    duration: float = documented(0.3, 's', 'step duration T_step')
    length: float = documented(0.15, 'm', 'step length along +x')
    apex: float = documented(0.05, 'm', 'swing apex height above the start')
    descent: float = documented(0.09, 's',
        'duration of the downward swing quintic (rise = duration - descent)')
    com_shift_x: float = documented(0.02, 'm', 'CoM pre-shift along x before the step')
    com_shift_y: float = documented(0.02, 'm', 'CoM pre-shift along y before the step')
    t_shift_start: float = documented(0.0, 's', 'start of the CoM pre-shift quintic (ends at t_start)')


@_pytree
class SwingGains:
    """Swing-foot PD (eq. 22): K_pS, K_oS position/orientation; K_vS, K_ωS velocity."""

    K_p: float = documented(1000.0, '1/s²', 'swing-foot position gain K_pS (eq. 22)')
    K_o: float = documented(1000.0, '1/s²', 'swing-foot orientation gain K_oS (eq. 22)')
    K_v: float = documented(60.0, '1/s', 'swing-foot linear velocity gain K_vS (eq. 22)')
    K_w: float = documented(60.0, '1/s', 'swing-foot angular velocity gain K_ωS (eq. 22)')


@_pytree
class HoldGains:
    """Top-priority joint PD on the joints the lab's 20-DoF model lacks (waist, wrists, neck):
    θ̈ = K_p (θ_0 − θ) − K_d θ̇ (critically damped at 20 rad/s)."""

    K_p: float = documented(400.0, '1/s²', 'stiffness of the joint hold on waist, wrists, neck')
    K_d: float = documented(40.0, '1/s', 'damping of the joint hold on waist, wrists, neck')


@_pytree
class TouchdownParams:
    """Touchdown detector (DESIGN §6.5): arms after the swing sole's normal force stayed below
    `threshold` [N] for `arm_time` [s]; the first crossing latches t_td; if nothing is detected
    by step end + `fallback` [s] the contact switches by time (flagged)."""

    threshold: float = documented(2.0, 'N', 'swing-sole normal force that detects touchdown')
    arm_time: float = documented(0.02, 's',
        'time the swing sole must stay unloaded before the detector arms')
    fallback: float = documented(0.1, 's',
        'switch contact by time this long after the step end if nothing is detected')


@_pytree
class ControllerParams:
    step: StepParams = dataclasses.field(default_factory=StepParams)
    swing: SwingGains = dataclasses.field(default_factory=SwingGains)
    hold: HoldGains = dataclasses.field(default_factory=HoldGains)
    touchdown: TouchdownParams = dataclasses.field(default_factory=TouchdownParams)
    schedule: GainSchedule = dataclasses.field(default_factory=GainSchedule)


@dataclasses.dataclass(frozen=True)
class ControllerOptions:
    """Static (trace-time) structure of the controller.

    dcm_gi_index: "dcm" (measured DCM, the name DCM-GI) or "vrp" (reference VRP, the lab's
      walking code) as the index point of the support share.
    torque: "exact" (joint rows of the mixed EoM) or "paper" (eq. 31-32, drops J_B2Cᵀ ṗ_ref).
    hold_extra_joints: hold waist, wrists and neck with the top-priority PD (DESIGN §6.8); with the
      "welded" joint structure (sim.joints) there are none to hold: no level.
    priority: "hierarchical" (strict priority, eq. 21) or "stacked" (REFERENCE §5.2).
    momentum_reference: the angular momentum rate DCM-GI receives in the RAA damper window.
      "crb" (default, the authors' code: RAA_RNS + vrp_CRB, REFERENCE §5.3): the CRB term of
      seed eq. 8, l̇_C,ref = I_C ω̇_B,ref + İ_C ω_B, with ω̇_B re-solved from the contact and
      swing rows before the damper rows; the base, not the feet, takes the arms' reaction.
      "whole_body" (this replica's first reading, DESIGN §6.2): A_M q̈_M,ref + Ȧ_M q̇_M of the
      commanded motion, so the feet are asked for the damper's reaction moment (~42 N·m in the
      first damped tick at the paper's point). Outside the window both are the whole-body rate.
    solver: the small SPD solves of the controller (controller.tasks, the same maths):
      "gauss_jordan" (default: G⁻¹ by m static in-place Gauss-Jordan steps, each one fused
      kernel on a GPU, then products), "unrolled" (Cholesky as m static vector steps and two
      substitutions) or "xla" (jax.scipy.linalg.cho_factor / cho_solve, a library call; on a
      GPU only: on a CPU two batched LAPACK calls at once hang XLA's thread pool, so the
      controller refuses it when traced, tasks.check_solver_backend); recorded with every result
      (options) like MJX's `impl`.
    cop_margin: None = plain DCM-GI (no unilateral limit); a float [m] = clip each foot's
      CoP into its sole rectangle shrunk by this margin (REFERENCE §3's CoP limiter). The
      clipped moment is what the torque then asks of the ground; the unrealised part of the
      commanded motion shows up as base rotation, which the compliant base gains allow.
    priority_kernel: "fused": the priority levels of each call as one Pallas kernel per rollout
      on a GPU (controller.fused_levels: the same maths as the gauss_jordan solver, equal to
      float32 rounding, not bitwise); off a GPU and under differentiation the XLA ops run. Needs
      priority "hierarchical" and solver "gauss_jordan". "xla": the XLA ops everywhere. "auto"
      (default): "fused" in a process with one NVIDIA GPU of compute capability ≥ 9.0 (where the
      kernels were timed) where those two options hold, else "xla" (plant.fused.chosen); off a
      GPU it is "xla", bitwise.
    centroidal_kernel: the same three choices for the tick's centroidal quantities (I_C, A_ang,
      İ_C, c_m, the bias accelerations) as one Pallas kernel per rollout on a GPU
      (plant.fused_centroidal: the same equations, equal to float32 rounding).
    mixed_kernel: the same three choices for the sole frames and the mixed-coordinate EoM (T,
      M_M = TᵀMT, the feet's J T and bias) as one Pallas kernel per rollout on a GPU
      (plant.fused_mixed).
      On one H200 at batch 32,768 the three controller kernels together run the closed loop 7 %
      faster than the XLA ops (docs/performance.md); a GPU map made with them differs from one
      made without them at knife-edge cells (rounding), so compare maps made at the same setting.
    cholesky_kernel: the same three choices for the physics step's two dense SPD solves
      (qacc_smooth = M⁻¹ qfrc_smooth and the Newton solver's H⁻¹ grad, MJX's cho_factor /
      cho_solve: cuSOLVER and cuBLAS on a GPU) as one Pallas kernel per rollout
      (plant.fused_cholesky, plant.physics); the closed loop's physics only: `bench`'s bare
      `mjx.step` keeps MJX's. "auto" needs a dense Jacobian, the Newton solver and a pyramidal
      cone (the default model's), else "xla". On one H200 at batch 32,768 the closed loop runs
      at 0.80 of bare `mjx.step` with all four kernels, 0.73 without this one (docs/performance.md).
    controller_model: the body the controller's model has (centroidal inertia I_C, the mixed
      mass matrix, gravity and bias forces). "plant" (default): the simulated body, as in the
      authors' setup, where controller and simulator read one body file. "nominal": the default
      body model (plant.bodies.DEFAULT_BODY_MODEL, unscaled torso) whatever the plant's body
      model and torso mass: a model-error study. Costs the kinematics / com_pos / crb / com_vel / rne
      stages once more per tick.
    """

    dcm_gi_index: str = documented("dcm", '-',
        '"dcm" (measured DCM) or "vrp" (reference VRP): index point of the DCM-GI support'
        ' share')
    momentum_reference: str = documented("crb", '-',
        '"crb" = the authors\' damper: in the RAA window DCM-GI gets the CRB rate of seed '
        'eq. 8 and ω̇_B is re-solved (REFERENCE §5.3); "whole_body" = A_M q̈_M,ref + Ȧ_M '
        'q̇_M of the commanded motion')
    torque: str = documented("exact", '-', '"exact" (joint rows of the mixed EoM) or "paper" (eq. 31-32)')
    hold_extra_joints: bool = documented(True, '-',
        'hold waist, wrists and neck with the top-priority joint PD')
    priority: str = documented("hierarchical", '-', '"hierarchical" (strict priority, eq. 21) or "stacked"')
    cop_margin: float | None = documented(0.005, 'm',
        '"none" = plain DCM-GI; a number = clip each foot\'s CoP into its sole shrunk by '
        'this margin')
    raa_damping: float = documented(1e-3, '-', 'relative damped-least-squares damping of the RAA level')
    raa_axes: tuple = documented((1.0, 1.0, 1.0), '-',
        'weights of the RAA rows about world x, y, z (1 = on, 0 = off)')
    solver: str = documented("gauss_jordan", '-',
        '"gauss_jordan" (in-place inverse by static fused steps, default), "unrolled" '
        '(Cholesky as static vector steps) or "xla" (cho_factor / cho_solve; GPU only: on a '
        'CPU its batched LAPACK calls hang, refused): the small SPD solves of the controller')
    priority_kernel: str = documented("auto", '-',
        '"auto" (default: "fused" in a process with one GPU of compute capability ≥ 9.0, with hierarchical priority and the '
        'gauss_jordan solver; else "xla"), "xla" (every product and elimination step of the '
        'priority levels an XLA op) or "fused" (the levels of each call in one Pallas kernel per '
        'rollout on a GPU, the XLA ops elsewhere and under differentiation; hierarchical '
        'priority, gauss_jordan solver)')
    centroidal_kernel: str = documented("auto", '-',
        '"auto" (default: "fused" in a process with one GPU of compute capability ≥ 9.0, else "xla"), "xla" (the centroidal '
        'quantities as XLA ops) or "fused" (one Pallas kernel per rollout on a GPU, the XLA ops '
        'elsewhere and under differentiation)')
    mixed_kernel: str = documented("auto", '-',
        '"auto" (default: "fused" in a process with one GPU of compute capability ≥ 9.0, else "xla"), "xla" (the sole frames '
        'and the mixed-coordinate EoM as XLA ops) or "fused" (one Pallas kernel per rollout on a '
        'GPU, the XLA ops elsewhere and under differentiation)')
    cholesky_kernel: str = documented("auto", '-',
        '"auto" (default: "fused" in a process with one GPU of compute capability ≥ 9.0, for a model with a dense '
        'Jacobian, the Newton solver and a pyramidal cone; else "xla"), "xla" (the physics step\'s SPD solves by '
        'MJX\'s cho_factor / cho_solve) or "fused" (one Pallas kernel per rollout on a GPU, the XLA ops elsewhere '
        'and under differentiation)')
    controller_model: str = documented("plant", '-',
        '"plant" (default: the controller knows the simulated body, as in the authors\' '
        'setup) or "nominal" (it keeps the default body model with an unscaled torso '
        'while the plant varies: a model-error study)')

    def __post_init__(self):
        for name, allowed in (("dcm_gi_index", ("dcm", "vrp")), ("torque", ("exact", "paper")),
                              ("controller_model", ("plant", "nominal")),
                              ("priority", ("hierarchical", "stacked")),
                              ("momentum_reference", ("crb", "whole_body")),
                              ("solver", SOLVERS), ("priority_kernel", KERNEL_CHOICES),
                              ("centroidal_kernel", KERNEL_CHOICES), ("mixed_kernel", KERNEL_CHOICES),
                              ("cholesky_kernel", KERNEL_CHOICES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"controller option {name}={getattr(self, name)!r}: expected one of {allowed}")
        if self.priority_kernel == "fused" and (self.priority, self.solver) != ("hierarchical", "gauss_jordan"):
            raise ValueError(f"controller option priority_kernel='fused' runs the hierarchical levels with the "
                             f"gauss_jordan solver; got priority={self.priority!r}, solver={self.solver!r}")
