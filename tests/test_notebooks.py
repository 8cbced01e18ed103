"""The notebooks in notebooks/: they execute end to end (tiny size) and are committed stripped.

Executing them is slow (each compiles its own rollout: a fresh kernel per notebook), so those
tests carry the `notebooks` marker: the default run includes them; deselect them explicitly
with ``pytest -m "not notebooks"``. Nothing here skips: a missing nbclient/ipykernel (the
"test" extra) is an error. Every cell runs under a per-cell timeout (HOAP2_NB_CELL_TIMEOUT,
seconds) and any cell error fails the test with the cell's traceback.

The kernel inherits this process's environment (JAX_COMPILATION_CACHE_DIR included, which JAX
reads on its own), with HOAP2_NB_SIZE=tiny, MUJOCO_GL=osmesa and JAX_PLATFORMS=cpu unless set.
XLA_FLAGS defaults to the CPU backend at -O0 (faster compiles, see below).
It runs in a temporary directory, so the notebooks' outputs (runs/notebooks/...) land there;
HOAP2_NB_EXECUTED_DIR, if set, receives the executed notebooks (with outputs) for inspection.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

NB_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))
CELL_TIMEOUT = int(os.environ.get("HOAP2_NB_CELL_TIMEOUT", "900"))


def test_notebooks_exist():
    names = [p.name for p in NOTEBOOKS]
    assert names == ["01_reproduce_paper.ipynb", "02_survival_maps.ipynb", "03_tune_damper.ipynb"], names


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_committed_notebooks_have_no_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    dirty = [i for i, c in enumerate(nb.cells) if c.cell_type == "code"
             and (c.get("outputs") or c.get("execution_count") is not None)]
    assert not dirty, f"{path.name}: cells {dirty} have outputs or an execution count; strip them " \
                      "(jupyter nbconvert --clear-output --inplace)"


@pytest.mark.notebooks
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, tmp_path, monkeypatch):
    monkeypatch.setenv("HOAP2_NB_SIZE", "tiny")
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "osmesa"))
    monkeypatch.setenv("JAX_PLATFORMS", os.environ.get("JAX_PLATFORMS", "cpu"))
    # XLA's CPU backend at -O0 compiles the rollout ~3x faster (measured on 2 cores: 78 s -> 25 s
    # for the forward rollout, 303 s -> 175 s for the tuning gradient) at the same run time for
    # these short horizons; compile time is most of each notebook's wall time.
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "--xla_backend_optimization_level=0"))
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=CELL_TIMEOUT, kernel_name="python3", allow_errors=False,
                            resources={"metadata": {"path": str(tmp_path)}})
    t0 = time.perf_counter()
    try:
        client.execute()
    except CellExecutionError as e:
        pytest.fail(f"{path.name}: a cell raised:\n{e}", pytrace=False)
    finally:
        keep = os.environ.get("HOAP2_NB_EXECUTED_DIR")  # e.g. a CI artifact folder
        if keep:
            Path(keep).mkdir(parents=True, exist_ok=True)
            nbformat.write(nb, Path(keep) / path.name)
    wall = time.perf_counter() - t0
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors, f"{path.name}: error outputs {errors}"
    print(f"{path.name}: executed in {wall:.1f} s")
