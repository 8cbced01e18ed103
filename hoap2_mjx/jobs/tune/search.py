"""Gradient-free search in u-space (host side, impure: NumPy RNG, timers): CMA-ES (pycma) and
uniform random search in the bounded box, one loop for both, within a budget.

A *strategy* proposes a generation of candidates U[λ, d] (`ask`) and learns their losses
(`tell`). A *budget* says whether the next generation fits (`fits`) and is charged what each
generation cost (`add(seconds, rollouts)`): `RolloutBudget` counts rollouts (the rollout-budget
comparison of `baselines`), `DeviceSeconds` the device time of the compiled calls (the race).
`search` runs the loop, keeps the best candidate (lowest loss, the first on ties) and calls
`on_generation` after each generation (traces, validation checkpoints).

`population_losses` is the one population evaluator: the mean loss over the batch of each
candidate (non-finite cases left out; none finite -> +inf) through the compiled forward
`case_losses_fn`, and the device seconds of the call.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np

from hoap2_mjx.jobs.tune.objective import case_losses_fn
from hoap2_mjx.jobs.tune.params import INIT_MARGIN
from hoap2_mjx.sim.cases import Cases

__all__ = ["DeviceSeconds", "RolloutBudget", "cma_strategy", "population_losses", "random_strategy", "require_cma",
           "search"]

CMA_METHODS = ("cma", "cma_gradient")


def require_cma(source: object, methods) -> None:
    """Refuse, before any work, a run whose methods need CMA-ES when pycma is not importable (a
    dependency of the package; an environment built without it, e.g. a bare device image, would
    otherwise fail after the gradient runs): a ConfigError naming the file, the methods, the fix."""
    need = [m for m in methods if m in CMA_METHODS]
    if not need:
        return
    try:
        import cma  # noqa: F401
    except ImportError:
        from hoap2_mjx.config import ConfigError

        raise ConfigError(f"{source}: the methods {need} need CMA-ES (pycma), which is not installed: "
                          "pip install cma, or leave them out of [race] methods") from None

NONFINITE_TELL = 1e30  # what CMA-ES is told for a non-finite loss


def population_losses(names, U: np.ndarray, batch: Cases, fctx) -> tuple[np.ndarray, float]:
    """Mean loss over the batch of each candidate U[λ, d] (u-space, columns in `names` order),
    non-finite cases left out (none finite -> +inf), and the device seconds of the call."""
    fn = case_losses_fn(fctx.spec)
    Uj = {n: jnp.asarray(np.repeat(U[:, i:i + 1], len(batch), axis=1), jnp.float32) for i, n in enumerate(names)}
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(Uj, batch, fctx))
    dt = time.perf_counter() - t0
    loss = np.asarray(out["loss"], np.float64)
    fin = np.isfinite(loss)
    mean = np.where(fin.any(axis=1), np.sum(np.where(fin, loss, 0), axis=1) / np.maximum(fin.sum(axis=1), 1), np.inf)
    return mean, dt


class Strategy(Protocol):
    def ask(self) -> np.ndarray: ...
    def tell(self, U: np.ndarray, losses: np.ndarray) -> None: ...


class _CMA:
    def __init__(self, x0: np.ndarray, sigma0: float, popsize: int, seed: int):
        import cma

        self.es = cma.CMAEvolutionStrategy(x0, sigma0, {"popsize": popsize, "seed": seed, "verbose": -9})

    def ask(self) -> np.ndarray:
        return np.asarray(self.es.ask())

    def tell(self, U: np.ndarray, losses: np.ndarray) -> None:
        self.es.tell(list(U), [float(v) if np.isfinite(v) else NONFINITE_TELL for v in losses])

    @property
    def favorite(self) -> np.ndarray:
        """CMA-ES's current estimate of the optimum (the distribution mean)."""
        return np.asarray(self.es.result.xfavorite)


class _Random:
    def __init__(self, x0: np.ndarray, popsize: int, rng: np.random.Generator):
        self.x0, self.popsize, self.rng, self.first = x0, popsize, rng, True

    def ask(self) -> np.ndarray:
        frac = self.rng.uniform(INIT_MARGIN, 1 - INIT_MARGIN, size=(self.popsize, len(self.x0)))
        U = np.log(frac / (1 - frac))
        if self.first:  # the first candidate is the start
            U[0], self.first = self.x0, False
        return U

    def tell(self, U: np.ndarray, losses: np.ndarray) -> None:
        pass


def cma_strategy(x0: np.ndarray, sigma0: float, popsize: int, seed: int) -> _CMA:
    """CMA-ES (pycma) from x0 with step sigma0."""
    return _CMA(x0, sigma0, popsize, seed)


def random_strategy(x0: np.ndarray, popsize: int, rng: np.random.Generator) -> _Random:
    """Uniform in the bounded box (sigmoid fractions in [INIT_MARGIN, 1 - INIT_MARGIN]); the
    first candidate of the first generation is x0."""
    return _Random(x0, popsize, rng)


class RolloutBudget:
    """A budget of rollouts: the next generation fits if its rollouts do."""

    def __init__(self, budget: float, per_generation: float):
        self.budget, self.per_generation, self.spent = budget, per_generation, 0.0

    def fits(self) -> bool:
        return self.spent + self.per_generation <= self.budget + 1e-9

    def add(self, seconds: float, rollouts: float) -> None:
        self.spent += rollouts


class DeviceSeconds:
    """Device seconds of the compiled calls: a call fits if the previous call's time does."""

    def __init__(self, budget: float):
        self.budget, self.spent, self.last, self.calls, self.rollouts = budget, 0.0, 0.0, 0, 0.0

    def fits(self) -> bool:
        return self.spent + self.last <= self.budget + 1e-9 if self.calls else self.spent < self.budget

    def add(self, seconds: float, rollouts: float) -> None:
        self.spent += seconds
        self.last = seconds
        self.calls += 1
        self.rollouts += rollouts


def search(strategy: Strategy, score: Callable[[np.ndarray], tuple[np.ndarray, float, float]], budget,
           x0: np.ndarray, on_generation: Callable[[np.ndarray, np.ndarray, tuple[float, np.ndarray]], None] | None = None
           ) -> tuple[float, np.ndarray]:
    """Generations of `strategy` while `budget.fits()`: score(U) -> (losses[λ], seconds,
    rollouts), charged to the budget; returns the best (loss, x) seen (x0 with +inf if none)."""
    best = (np.inf, x0)
    while budget.fits():
        U = strategy.ask()
        losses, seconds, rollouts = score(U)
        budget.add(seconds, rollouts)
        strategy.tell(U, losses)
        k = int(np.argmin(losses))
        if losses[k] < best[0]:
            best = (float(losses[k]), np.array(U[k]))
        if on_generation is not None:
            on_generation(U, losses, best)
    return best
