"""The traced-program cache: a warm start without tracing or lowering.

JAX's persistent compilation cache (`engine.enable_compilation_cache`) spares a warm start
XLA's compile, but not the trace and the lowering to StableHLO that compute the cache's key:
for the closed loop that is 7-11 s on a GPU host and ~7 s on a 2-core CPU, most of a warm
sweep's first chunk. This cache keeps the lowered program itself on disk (`jax.export`: the
StableHLO and its calling convention, serialised). A warm start deserialises it (well under a
second) and jits the exported call, whose compile the persistent cache then serves. Cold and
warm starts both compile that same exported module, so they share one compilation-cache entry,
and its results are the traced function's bitwise (the same StableHLO; tests/test_programs.py).

Key: SHA-256 over the package's source files and its model assets (the code the trace runs and
the model it closes over; not the packaged run, sweep and tune files, whose values reach the
program through the spec and the inputs), the jax, jaxlib and mujoco versions, the backend, the function's name and its
static description (a `RolloutSpec`'s repr), and the call's input tree and avals. The output
tree is stored beside the program (pickled PyTreeDef). The plain jitted function runs instead
when the cache is off (`enable(None)`, the default until the CLI enables the compilation cache),
with more than one local device (an exported program here carries no sharding), when the
serialiser is missing, or (with a warning) when the program cannot be exported; an unreadable
program file is warned about and exported again. The fused kernels' Triton calls are exported
without JAX's cross-version check: the key pins the versions that read the file.

Host side and impure (files, a process-wide directory); the programs themselves are pure.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp

_DIR: Path | None = None


def enable(path: str | os.PathLike | None) -> Path | None:
    """Keep traced programs under `path` (None: off). Returns the directory."""
    global _DIR
    _DIR = None if path is None else Path(path)
    if _DIR is not None:
        _DIR.mkdir(parents=True, exist_ok=True)
    return _DIR


def directory() -> Path | None:
    return _DIR


@functools.cache
def package_digest() -> str:
    """SHA-256 of the package's Python sources and model assets (path and bytes)."""
    root = Path(__file__).resolve().parents[1]
    files = [q for q in root.rglob("*.py")] + [q for q in (root / "assets").rglob("*") if q.is_file()]
    h = hashlib.sha256()
    for p in sorted(files):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _versions() -> str:
    import jaxlib
    import mujoco

    return f"jax {jax.__version__} jaxlib {jaxlib.__version__} mujoco {mujoco.__version__} " \
           f"backend {jax.default_backend()} x64 {jax.config.jax_enable_x64}"


def program_key(name: str, static: str, in_tree, avals) -> str:
    h = hashlib.sha256()
    for part in (package_digest(), _versions(), name, static, str(in_tree),
                 ";".join(f"{a.shape}{a.dtype}" for a in avals)):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:32]


def cached(fn, name: str, static: str):
    """fn(*args) (jitted, pytrees of arrays and Python scalars in and out) through the program
    cache: the same values, the first call per input signature loading the exported program
    from disk when the cache holds it (no trace), else exporting and saving it."""
    compiled: dict = {}

    def call(*args):
        if _DIR is None or jax.local_device_count() != 1:
            return fn(*args)
        leaves, in_tree = jax.tree.flatten(args)
        leaves = [jnp.asarray(x) for x in leaves]
        avals = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
        sig = (str(in_tree), tuple((a.shape, str(a.dtype)) for a in avals))
        if sig not in compiled:
            got = _load_or_export(fn, name, static, in_tree, avals)
            if got is None:
                return fn(*args)
            compiled[sig] = got
        run, out_tree = compiled[sig]
        return jax.tree.unflatten(out_tree, run(*leaves))

    return call


def _disabled_checks(export) -> list:
    """The export checks a cached program may skip: the fused kernels' Triton custom calls
    (controller.fused_levels, plant.fused_centroidal) carry no cross-version guarantee, and none
    is needed here: the key holds the jax, jaxlib and backend versions that read the file."""
    return [export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]


def _load_or_export(fn, name, static, in_tree, avals):
    try:
        from jax import export
        from jax._src.export import serialization  # noqa: F401  (needs flatbuffers)
    except ImportError:
        return None
    key = program_key(name, static, in_tree, avals)
    path = _DIR / f"{name}-{key}.jaxexport"
    tree_path = path.with_suffix(".tree")
    if path.exists() and tree_path.exists():
        try:
            exp = export.deserialize(bytearray(path.read_bytes()))
            out_tree = pickle.loads(tree_path.read_bytes())
            return jax.jit(exp.call), out_tree
        except Exception as e:  # noqa: BLE001  (a truncated or foreign file: export again)
            warnings.warn(f"program cache: {path.name} unreadable ({type(e).__name__}: {e}); exporting it again")
    box = {}

    def flat(*ls):
        out = fn(*jax.tree.unflatten(in_tree, ls))
        out_leaves, box["tree"] = jax.tree.flatten(out)
        return tuple(out_leaves)

    try:
        exp = export.export(jax.jit(flat), disabled_checks=_disabled_checks(export))(*avals)
    except Exception as e:  # noqa: BLE001  (a program the serialiser cannot hold: run it traced)
        warnings.warn(f"program cache: {name} not exported ({type(e).__name__}: {str(e)[:200]}); "
                      "it is traced on every start")
        return None
    for p, data in ((path, exp.serialize()), (tree_path, pickle.dumps(box["tree"]))):
        tmp = p.with_suffix(p.suffix + f".{os.getpid()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, p)  # atomic: a concurrent reader sees the old file or the whole new one
    return jax.jit(exp.call), box["tree"]
