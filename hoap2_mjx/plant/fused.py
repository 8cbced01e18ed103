"""What the fused Pallas (Triton) kernels share: where they compile, their launch parameters, the
small tile helpers, and the derivative they take from the XLA stage they replace.

The kernels (controller.fused_levels, plant.fused_centroidal, plant.fused_mixed) run one Triton
program per rollout on a GPU; off a GPU and under differentiation the XLA stage runs instead.
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp

Array = jax.Array

_HI = jax.lax.Precision.HIGHEST  # fp32 products (Triton's IEEE path, no TF32)


def on_gpu() -> bool:
    """Whether JAX's default backend is a GPU: where the fused kernels compile."""
    return jax.default_backend() == "gpu"


KERNEL_CHOICES = ("auto", "xla", "fused")  # ControllerOptions.{priority,centroidal,mixed}_kernel


MEASURED_COMPUTE_CAPABILITY = 9.0  # "auto" runs the kernels from here up: Hopper, the H100 / H200 they were timed on


def chosen(choice: str, applicable: bool = True) -> bool:
    """Whether a stage runs its fused kernel (trace time): "fused" yes, "xla" no, "auto" where it
    is measured faster, a process with one NVIDIA GPU of compute capability ≥ 9.0
    (docs/performance.md: at batch 32,768 on an H200 the four kernels run the closed loop at 0.80
    of bare mjx.step, XLA's ops at 0.68; older cards and other vendors' were not timed). Not with several local
    devices: the sweeps shard the batch by jit's automatic partitioning, which has no rule for a
    Pallas custom call, so it could run every rollout on every device. Not where the stage's
    options do not apply (`applicable`) or Pallas's Triton backend is gone (JAX deprecates it).
    Off a GPU "auto" is "xla" exactly: the same ops, bitwise."""
    if choice not in KERNEL_CHOICES:
        raise ValueError(f"fused kernel choice {choice!r}: expected one of {KERNEL_CHOICES}")
    if choice != "auto":
        return choice == "fused"
    return (applicable and on_gpu() and jax.local_device_count() == 1
            and compute_capability() >= MEASURED_COMPUTE_CAPABILITY and _triton_available())


def compute_capability() -> float:
    """The first local device's CUDA compute capability (9.0 for an H100), 0 where it has none
    (a CPU, a ROCm GPU)."""
    try:
        return float(getattr(jax.local_devices()[0], "compute_capability", ""))
    except ValueError:
        return 0.0


def auto_kernels() -> str:
    """What the options' "auto" kernels run in this process: "fused" or "xla" (`chosen`); recorded
    with every result (provenance) and part of the traced-program cache's key."""
    return "fused" if chosen("auto") else "xla"


@functools.cache
def _triton_available() -> bool:
    try:
        from jax.experimental.pallas import triton  # noqa: F401
    except ImportError:
        return False
    return True


# JAX 0.11 deprecates Pallas's Triton backend (Mosaic GPU is its successor) and warns at every
# lowering of a Triton pallas_call; the kernels keep it (their programs are one rollout each, with
# no tensor-core tiles for Mosaic's warpgroups) until JAX removes it. Filtered by its exact text.
TRITON_DEPRECATION = r"The Pallas Triton backend is deprecated and will be removed in a future JAX version"


@functools.cache
def _filter_triton_deprecation() -> None:
    """Ignore `TRITON_DEPRECATION` (that message, as a DeprecationWarning, for the process) once a
    fused kernel is first compiled: JAX raises it when the jit around the whole rollout is
    lowered, after the kernel's trace, so a filter scoped to the call site would not see it."""
    warnings.filterwarnings("ignore", message=TRITON_DEPRECATION, category=DeprecationWarning)


def triton_params(num_warps: int) -> dict:
    """`pallas_call` keyword arguments for a Triton kernel of `num_warps` warps per program, one
    pipeline stage (the fused kernels have no loads to pipeline). The class has been renamed across
    JAX versions (CompilerParams, earlier TritonCompilerParams); none found: Pallas's defaults."""
    _filter_triton_deprecation()
    from jax.experimental.pallas import triton as plgpu
    cls = getattr(plgpu, "CompilerParams", None) or getattr(plgpu, "TritonCompilerParams", None)
    return {} if cls is None else {"compiler_params": cls(num_warps=num_warps, num_stages=1)}


def pad(a: Array, *shape: int) -> Array:
    """`a` zero-padded at the end of each axis to `shape` (the kernels' power-of-two tiles)."""
    return jnp.pad(a, [(0, s - n) for s, n in zip(shape, a.shape)])


def dot(a: Array, b: Array, ta: bool = False, tb: bool = False) -> Array:
    """a·b, aᵀ·b (ta) or a·bᵀ (tb) of 2-D tiles inside a kernel, fp32."""
    dims = (((0 if ta else 1,), (1 if tb else 0,)), ((), ()))
    return jax.lax.dot_general(a, b, dims, precision=(_HI, _HI), preferred_element_type=jnp.float32)


def cross(a, b) -> list:
    """a × b of 3-vectors given as 3 components each (scalars or vectors over a kernel's bodies)."""
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def with_reference_derivative(kernel, reference, *args):
    """kernel(*args), whose JVP (and so its gradient) is the XLA reference's: jax.jvp(reference)
    gives primal and tangent alike, so under differentiation the kernel does not run."""
    @jax.custom_jvp
    def fused(*a):
        return kernel(*a)

    @fused.defjvp
    def fused_jvp(primals, tangents):
        return jax.jvp(reference, primals, tangents)

    return fused(*args)
