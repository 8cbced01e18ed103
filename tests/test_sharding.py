"""The sweep's batch axis sharded over 4 forced host devices gives the single-device results."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    from hoap2_mjx.jobs import sweep
    sw = sweep.parse_sweep({
        "name": "shard", "base": "paper_obstacle", "chunk_size": 4, "duration": 0.3,
        "axes": {"scenario.obstacle_height": {"values": [0.0, 0.01, 0.02, 0.03]}},
        "schedules": {"no_damping": {"preset": "paper_obstacle_nodamping"}, "paper": {"preset": "paper_obstacle"}},
    }, "shard.toml")
    ds = sweep.open_results(sweep.run_sweep(sw, sys.argv[1], progress=False, outputs="full").parent)
    print(json.dumps({"devices": jax.local_device_count(),
                      "peak_lC_pre": ds["peak_lC_pre"].values.tolist(),
                      "dcm_err": ds["cost_dcm_err"].values.tolist()}))
""")


def _run(tmp_path, name, ndev):
    flags = os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={ndev}"
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path / name)], env=env, capture_output=True,
                         text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_four_host_devices_match_one(tmp_path):
    four = _run(tmp_path, "four", 4)
    one = _run(tmp_path, "one", 1)
    assert four["devices"] == 4 and one["devices"] == 1
    np.testing.assert_allclose(four["peak_lC_pre"], one["peak_lC_pre"], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(four["dcm_err"], one["dcm_err"], rtol=1e-4, atol=1e-9)
