"""The loaded model and the compiled rollout functions, shared by every command.

One `Engine` per joint structure per process (`Engine.get(joints)`: "held", the MJCF's 25
hinges, or "welded", the authors' 20; model.JOINT_STRUCTURES): the MJCF is parsed once, names
resolved once, and each distinct static `RolloutSpec` is compiled once (cached by spec; its
`joints` must be the engine's); a batch is vmapped over
(ControllerParams, Scenario) pytrees whose leaves carry a leading batch axis.
"""

from __future__ import annotations

import dataclasses
import functools
import platform
import subprocess
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hoap2_mjx import xla_flags
from hoap2_mjx.plant import dynamics, model
from hoap2_mjx.sim import rollout


@dataclasses.dataclass(eq=False)  # identity hash: methods are cached per engine
class Engine:
    mj_model: object
    idx: model.ModelIndex
    mx: object
    tables: dynamics.BodyTables

    @classmethod
    def get(cls, joints: str = model.DEFAULT_JOINTS) -> "Engine":
        """The process's engine of the joint structure `joints` (a run config's `sim.joints`)."""
        return cls._get(model.check_joints(joints))

    @classmethod
    @functools.cache
    def _get(cls, joints: str) -> "Engine":
        m = model.load(joints)
        return cls(mj_model=m, idx=model.index(m), mx=model.put(m), tables=dynamics.body_tables(m))

    @property
    def joints(self) -> str:
        return self.idx.joints

    def _check(self, spec: rollout.RolloutSpec) -> None:
        if spec.joints != self.joints:
            raise ValueError(f"a {spec.joints!r} rollout spec on the {self.joints!r} engine: "
                             f"use Engine.get({spec.joints!r})")

    @property
    def dt(self) -> float:
        return float(self.mj_model.opt.timestep)

    @functools.cache
    def single(self, spec: rollout.RolloutSpec):
        """jit(rollout) for one scenario: (params, scenario, fall) -> (metrics, signals)."""
        self._check(spec)
        return jax.jit(lambda p, sc, fall: rollout.rollout(self.mx, self.idx, self.tables, p, sc, fall, spec))

    @functools.cache
    def batched(self, spec: rollout.RolloutSpec):
        """jit(vmap(rollout)) metrics only: (params[B], scenario[B], fall) -> metrics[B]."""
        self._check(spec)

        def one(p, sc, fall):
            return rollout.rollout(self.mx, self.idx, self.tables, p, sc, fall, spec)[0]
        return jax.jit(jax.vmap(one, in_axes=(0, 0, None)))


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Turn on JAX's persistent compilation cache (host side, impure: global JAX config).

    A closed-loop rollout takes ~50 s to compile on a GPU and minutes for its gradient; with
    the cache a second `sweep`/`tune` of the same shapes starts in seconds. Directory:
    `path`, else $HOAP2_MJX_CACHE, else ~/.cache/hoap2-mjx/jax; "off" (or "") disables it.
    A cache directory already configured (JAX_COMPILATION_CACHE_DIR, a test harness) is kept.
    With its own directory it also keeps the traced programs of the batched rollouts under
    `programs/` (sim.programs: a warm start without tracing; HOAP2_MJX_PROGRAMS=off keeps only
    the compilation cache; HOAP2_MJX_PROGRAMS_MAX_MB bounds them, 1024 by default, least
    recently used removed first). JAX's own cache is not bounded unless JAX is told to
    (JAX_COMPILATION_CACHE_MAX_SIZE, in bytes; its eviction needs the `filelock` package).
    Returns the directory used, or None when disabled.
    """
    import os

    from hoap2_mjx.sim import programs

    # checked first, whatever the caches: a bad value is an error even where it has no effect
    max_bytes = programs.max_bytes_from_env(os.environ.get("HOAP2_MJX_PROGRAMS_MAX_MB"))
    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    path = os.environ.get("HOAP2_MJX_CACHE", "~/.cache/hoap2-mjx/jax") if path is None else path
    if not path or path.lower() == "off":
        return None
    path = str(Path(path).expanduser())
    Path(path).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    if os.environ.get("HOAP2_MJX_PROGRAMS", "on").lower() != "off":
        programs.enable(Path(path) / "programs", max_bytes)
    return path


def stack(items):
    """Stack a list of float pytrees into one pytree of (B,) float32 arrays."""
    return jax.tree.map(lambda *x: jnp.stack([jnp.asarray(v, jnp.float32) for v in x]), *items)


def to_numpy(tree):
    return jax.tree.map(np.asarray, tree)


def git_revision(root: Path) -> str:
    """The short commit of the checkout at `root`, "-dirty" appended where its tracked files
    differ from that commit (a working tree that ran uncommitted code, or a copy of one whose
    history is older); "unknown" without git (a wheel install)."""
    git = lambda *args: subprocess.run(["git", *args], capture_output=True, text=True, cwd=root, timeout=5)
    try:
        rev = git("rev-parse", "--short=7", "HEAD").stdout.strip()
        dirty = bool(rev) and git("diff", "--quiet", "HEAD").returncode == 1
    except Exception:  # noqa: BLE001  (no git executable)
        rev, dirty = "", False
    return (rev + "-dirty" * dirty) or "unknown"


def provenance() -> dict:
    """Versions, git revision and device: written next to every result. `auto_kernels`: what
    the controller options' "auto" kernels run in this process ("fused" or "xla",
    plant.fused.chosen), so that a result made with the default says which programs made it."""
    import mujoco
    import optax

    from hoap2_mjx.plant import fused

    rev = git_revision(Path(__file__).resolve().parents[1])
    from hoap2_mjx import __version__

    dev = jax.devices()[0]
    return {"hoap2_mjx": __version__, "git_revision": rev, "jax": jax.__version__,
            "mujoco": mujoco.__version__, "optax": optax.__version__, "numpy": np.__version__,
            "python": platform.python_version(), "device": f"{dev.platform}:{dev.device_kind}",
            "device_count": jax.device_count(), "process_count": jax.process_count(),
            "xla_flags": xla_flags.in_force(), "auto_kernels": fused.auto_kernels()}
