"""Parameter identification from bench data: fit the simulator's parameters to test-bench records
and to the servovalve's acceptance curves, with the uncertainty of each estimate.

- :mod:`~identification.experiment`: the experiment file (records, fitted parameters, noise levels).
- :mod:`~identification.fit`: residuals through the solver, Levenberg-Marquardt and optax, covariances
  (:func:`identification.fit.fit`; the package does not re-export it, so that the module keeps its name).
- :mod:`~identification.shooting`: the same fit by multiple shooting, for long records and poor starts.
- :mod:`~identification.diagnostics`: model-error checks of a fit (consistency, residual whiteness).
- :mod:`~identification.fleet`: many units' fits and the population behind them.
- :mod:`~identification.report`: the fit's files (``fit.json``, fitted parameters, plots).
- :mod:`~identification.valve`: the servovalve's static acceptance curves and their fit.
"""

from identification.experiment import ExperimentError, Setup, load_experiments
from identification.fit import Experiment, FitParameter, FitResult, residual_function, simulate_experiment
from identification.report import write_fit_outputs

__all__ = [
    "Experiment", "ExperimentError", "FitParameter", "FitResult", "Setup", "load_experiments",
    "residual_function", "simulate_experiment", "write_fit_outputs",
]
