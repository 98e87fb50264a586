"""The closed-loop figure on rows of parameter values: forward by the Monte Carlo's chunks, its Jacobian
by forward mode through the solver."""

from __future__ import annotations

import numpy as np

from fcsjax.montecarlo.allocation.limit import FIGURES, AllocationError
from fcsjax.montecarlo.programs import figure_jacobian
from fcsjax.montecarlo.run import run_montecarlo
from fcsjax.montecarlo.spec import Spec

# --------------------------------------------------------------------------------------------------
# The closed-loop figure
# --------------------------------------------------------------------------------------------------


class ClosedLoopFigure:
    """A figure of the Monte Carlo scenario on rows of parameter values (SI, the spec's variables):
    :meth:`values` by the Monte Carlo's chunks, :meth:`jacobian` by forward mode through the solver."""

    def __init__(self, spec: Spec, scenario: str, figure: str, chunk_size: int | None = None):
        self.spec, self.scenario, self.chunk_size = spec, scenario, chunk_size
        self.metric = FIGURES[figure][:2]
        sc = spec.scenario(scenario)
        if sc.name == "sweep":
            raise AllocationError("allocate: the step and sine scenarios only (a sweep's figure is a maximum over "
                                  "its frequencies, not differentiated)")
        self.sc = sc
        import jax

        self.n_devices = len(jax.devices())

    def values(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        res = run_montecarlo(self.spec, x.shape[0], self.scenario, values=x, chunk_size=self.chunk_size,
                             gradients=False, progress=None)
        name, absolute = self.metric
        f = np.asarray(res["table"][name], dtype=float)
        return (np.abs(f) if absolute else f), np.asarray(res["ok"], dtype=bool)

    def jacobian(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = x.shape[0]
        size = max(8, 1 << (m - 1).bit_length())  # a few batch sizes: one compile each
        size = -(-size // self.n_devices) * self.n_devices
        padded = np.concatenate([x, np.tile(self.spec.nominal_values(), (size - m, 1))])
        r = figure_jacobian(self.spec, self.sc, padded, self.metric)
        return r["figure"][:m], r["gradient"][:m], r["ok"][:m].astype(bool)
