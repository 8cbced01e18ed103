"""hoap2-mjx: HOAP-2 balance control after an unknown-obstacle impact, in MuJoCo MJX.

Module map (one concept each):
  model      the MJCF scene and every name resolved into index arrays
  scenario   plant variation (obstacle, contact, mass): the one function that edits mjx.Model
  dynamics   centroidal quantities (I_C, H_C, J_ω, l_C, İ_C, c_m), seed eq. 1-8, 17-20
  mixed      sole frames and the mixed-coordinate equation of motion (eq. 1-2, 31)
  controller/  the whole-body torque controller (DCM, swing, DCM-GI, priorities, RAA, torque)
"""

import contextlib as _contextlib
import sys as _sys

with _contextlib.redirect_stdout(_sys.stderr):  # mjx prints "Failed to import warp" on stdout
    import mujoco.mjx  # noqa: F401

__version__ = "0.1.0"
