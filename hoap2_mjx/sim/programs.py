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

Size: the directory is kept under `max_bytes` (1 GiB unless `enable` is told otherwise,
$HOAP2_MJX_PROGRAMS_MAX_MB through the CLI): after each save the least recently used programs
(a load touches its file) are removed until the rest fit, never the one just saved. Every code
change is a new key, so without a bound the directory would grow by one program per version.

Host side and impure (files, a process-wide directory); the programs themselves are pure.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import pickle
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp

_DIR: Path | None = None
DEFAULT_MAX_BYTES = 1 << 30
_MAX_BYTES = DEFAULT_MAX_BYTES


def max_bytes_from_env(megabytes: str | None) -> int:
    """The size bound from $HOAP2_MJX_PROGRAMS_MAX_MB (a positive number of MiB; unset or empty:
    DEFAULT_MAX_BYTES), or a ValueError naming the variable."""
    if not megabytes:
        return DEFAULT_MAX_BYTES
    try:
        mb = float(megabytes)
    except ValueError:
        mb = math.nan
    if not (math.isfinite(mb) and mb > 0):
        raise ValueError(f"HOAP2_MJX_PROGRAMS_MAX_MB must be a positive number of megabytes, got {megabytes!r}")
    return max(1, int(mb * (1 << 20)))


def enable(path: str | os.PathLike | None, max_bytes: int = DEFAULT_MAX_BYTES) -> Path | None:
    """Keep traced programs under `path` (None: off), at most `max_bytes` of them (least recently
    used removed first). Returns the directory."""
    global _DIR, _MAX_BYTES
    if max_bytes <= 0:
        raise ValueError(f"program cache: max_bytes must be positive, got {max_bytes}")
    _DIR = None if path is None else Path(path)
    _MAX_BYTES = int(max_bytes)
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
    """What besides the package's files and the call decides the traced program: the versions,
    the backend, x64, and what the options' "auto" kernels run here (plant.fused.chosen: a cache
    shared by two kinds of card keeps one program for each)."""
    import jaxlib
    import mujoco

    from hoap2_mjx.plant import fused

    return f"jax {jax.__version__} jaxlib {jaxlib.__version__} mujoco {mujoco.__version__} " \
           f"backend {jax.default_backend()} x64 {jax.config.jax_enable_x64} " \
           f"auto_kernels {fused.auto_kernels()}"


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
            os.utime(path)  # used now: the last to be evicted
            return jax.jit(exp.call), out_tree
        except Exception as e:  # noqa: BLE001  (a truncated or foreign file: export again)
            warnings.warn(f"program cache: {path.name} unreadable ({type(e).__name__}: {e}); exporting it again")
    box = {}

    def flat(*ls):
        try:
            out = fn(*jax.tree.unflatten(in_tree, ls))
        except Exception:
            box["traced_fn_raised"] = True  # the function's own error (bad input): not the serialiser's
            raise
        out_leaves, box["tree"] = jax.tree.flatten(out)
        return tuple(out_leaves)

    try:
        exp = export.export(jax.jit(flat), disabled_checks=_disabled_checks(export))(*avals)
    except Exception as e:  # noqa: BLE001  (a program the serialiser cannot hold: run it traced)
        if box.get("traced_fn_raised"):
            raise  # tracing it without the cache would raise the same: say it once, as it is
        warnings.warn(f"program cache: {name} not exported ({type(e).__name__}: {str(e)[:200]}); "
                      "it is traced on every start")
        return None
    for p, data in ((path, exp.serialize()), (tree_path, pickle.dumps(box["tree"]))):
        tmp = p.with_suffix(p.suffix + f".{os.getpid()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, p)  # atomic: a concurrent reader sees the old file or the whole new one
    evict(keep=path)
    return jax.jit(exp.call), box["tree"]


def evict(keep: Path | None = None) -> list[Path]:
    """Remove the least recently used programs (file mtime) until the directory holds at most
    the size bound; never `keep`. Returns the programs removed. A file another process removed
    meanwhile is skipped."""
    if _DIR is None:
        return []
    entries = []
    for p in _DIR.glob("*.jaxexport"):
        try:
            st = p.stat()
            tree = p.with_suffix(".tree")
            size = st.st_size + (tree.stat().st_size if tree.exists() else 0)
        except FileNotFoundError:
            continue
        entries.append((st.st_mtime, p, size))
    total = sum(size for _, _, size in entries)
    removed = []
    for _, p, size in sorted(entries, key=lambda e: e[0]):
        if total <= _MAX_BYTES:
            break
        if keep is not None and p == keep:
            continue
        for q in (p, p.with_suffix(".tree")):
            q.unlink(missing_ok=True)
        total -= size
        removed.append(p)
    return removed
