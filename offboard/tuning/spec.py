"""The tuning sweep's definition: the grid of (K poles, K_f poles, Z rule) combinations, the spec of the whole
study, its units of work (Task) and result, and each run's disturbance seed.

A run's seed comes from numpy's SeedSequence(seed, spawn_key=(combination, run)), so the rows do not depend on
how the runs are split into tasks or where they run.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from offboard.control.scenario import Scenario
from offboard.errors import ConfigError

__all__ = ["Combination", "SweepResult", "SweepSpec", "Task", "grid", "run_seed"]


@dataclass(frozen=True)
class Combination:
    """One point of the grid: poles of A + BK and A + BK_f (None: the scenario's, possibly LQR) and the Z rule."""

    index: int
    k_poles: tuple | None
    kf_poles: tuple | None
    tube_method: str  # "rpi_sequence" (Z = Z_i, i = z_iterations) | "mrpi_outer" (eps = z_eps)
    z_iterations: int
    z_eps: float

    def scenario(self, base: Scenario) -> Scenario:
        """The base scenario with this combination's poles and Z rule."""
        sc = base.with_poles(self.k_poles, self.kf_poles)
        return replace(sc, tube_method=self.tube_method, tube_iterations=self.z_iterations, tube_eps=self.z_eps)


@dataclass(frozen=True)
class SweepSpec:
    """The whole study: a base scenario, the grid, and the closed-loop runs of every combination."""

    scenario: Scenario
    combinations: tuple
    runs: int = 10
    steps: int = 60
    seed: int = 0
    axis: str = "y"  # the axis of the plots' sets and of the Pareto choice (the wall axis in the paper)


@dataclass(frozen=True)
class Task:
    """A unit of work: one combination's design plus its runs run_start..run_stop-1 (picklable)."""

    scenario: Scenario
    combination: Combination
    run_start: int
    run_stop: int
    steps: int
    seed: int
    axis: str


@dataclass
class SweepResult:
    rows: list  # one dict per combination (keys COLUMNS), in combination order
    pareto: list  # indices of the Pareto-best rows
    plot_data: list  # per combination: {"Z": V, "X_f": V, "X_N": V} vertex arrays on spec.axis (or None)
    spec: SweepSpec | None = field(repr=False, default=None)


def grid(k_poles: list, kf_poles: list, z_iterations: list | None = None, z_eps: list | None = None,
         base: Scenario | None = None) -> tuple:
    """All combinations K x K_f x Z-rule in a fixed order (K outermost, then K_f, then the Z rule).

    Empty/None lists mean "the base scenario's value"; give z_iterations (rpi_sequence) or z_eps
    (mrpi_outer), not both."""
    if z_iterations and z_eps:
        raise ConfigError("--z-iterations/--eps: give one of them, not both")
    ks = list(k_poles) or [None]
    kfs = list(kf_poles) or [None]
    if z_eps:
        zs = [("mrpi_outer", base.tube_iterations if base else 6, float(e)) for e in z_eps]
    elif z_iterations:
        zs = [("rpi_sequence", int(i), base.tube_eps if base else 0.01) for i in z_iterations]
    else:
        zs = [(base.tube_method, base.tube_iterations, base.tube_eps) if base else ("rpi_sequence", 6, 0.01)]
    out: list[Combination] = []
    for k in ks:
        for kf in kfs:
            for method, it, eps in zs:
                out.append(Combination(len(out), k, kf, method, it, eps))
    return tuple(out)


def run_seed(seed: int, combination: int, run: int) -> int:
    """The disturbance seed of one run: SeedSequence(seed, spawn_key=(combination, run)) -> a 64-bit int."""
    ss = np.random.SeedSequence(entropy=int(seed), spawn_key=(int(combination), int(run)))
    return int(ss.generate_state(1, np.uint64)[0])
