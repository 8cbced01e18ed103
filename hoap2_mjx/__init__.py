"""hoap2-mjx: HOAP-2 balance control after an unknown-obstacle impact, in MuJoCo MJX.

Packages, bottom layer first (each imports only those listed before it; tests/test_hygiene.py):
  plant/       the robot and its world: the MJCF scene and its index (model), the body models
               (bodies), the scenario that edits the mjx.Model (scenario), centroidal and
               mixed-coordinate dynamics (dynamics, mixed), contact forces (contacts)
  controller/  the whole-body torque controller: DCM stepping, swing, DCM-GI, priorities,
               the RAA damper and its gain schedule, the torque (wbc)
  sim/         closed-loop rollouts in one lax.scan (rollout), touchdown detector, fall and
               survival metrics, damper diagnostics, the compiled-function engine, batches
  config/      the TOML files (run, sweep, tune, study) parsed and validated into those types
  outputs/     figures, maps, signal files, JSON
  jobs/        what the commands do: simulate, sweep, fidelity, tune, bench, trace, profile
  cli          the `hoap2-mjx` command line
docs/design.md has the module-by-module map and each paper equation's code.
"""
from hoap2_mjx import xla_flags as _xla_flags

_xla_flags.apply()  # before JAX starts a backend: batch-invariant CPU results (xla_flags.py)

import contextlib as _contextlib  # noqa: E402
import io as _io  # noqa: E402
import sys as _sys  # noqa: E402

# mujoco.mjx print()s "Failed to import warp" / "Failed to import mujoco_warp" to stdout on
# import when the optional warp-lang backend is absent (a normal install: this package runs
# impl="jax"). A new user reads it as an error, so it is dropped here, the package's one import
# point of mujoco.mjx; any other output of the import is passed on unchanged.
_WARP_MESSAGES = ("Failed to import warp", "Failed to import mujoco_warp")
with _contextlib.redirect_stdout(_io.StringIO()) as _buf:
    import mujoco.mjx  # noqa: F401
for _line in _buf.getvalue().splitlines(keepends=True):
    if not _line.startswith(_WARP_MESSAGES):
        _sys.stdout.write(_line)

__version__ = "0.1.0"
