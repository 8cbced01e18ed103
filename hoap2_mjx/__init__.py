"""hoap2-mjx: HOAP-2 balance control after an unknown-obstacle impact, in MuJoCo MJX.

Module map (one concept each):
  model      the MJCF scene and every name resolved into index arrays
  scenario   plant variation (obstacle, contact, mass): the one function that edits mjx.Model
  dynamics   centroidal quantities (I_C, H_C, J_ω, l_C, İ_C, c_m), seed eq. 1-8, 17-20
  mixed      sole frames and the mixed-coordinate equation of motion (eq. 1-2, 31)
  controller/  the whole-body torque controller (DCM, swing, DCM-GI, priorities, RAA, torque)
"""

import contextlib as _contextlib
import io as _io
import sys as _sys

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
