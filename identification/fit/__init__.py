"""Fit physical parameters to bench records through the differentiable model, with their uncertainty.

An :class:`Experiment` is one record: a system (the single-actuator :class:`fcsjax.Rig`, or the
active-active plant), its parameters apart from the fitted ones, the inputs that drove it (for a
measured record, :class:`fcsjax.physics.signals.Sampled` signals of the logged columns), the sample times, and
the measured channels with the noise level of each (SI). Several experiments share the fitted
parameters of one :func:`fit`.

The residual of channel c at sample k is ``(simulated - measured) / sigma_c``: with the right noise
levels it is a unit normal, and the cost ``0.5 sum r^2`` is the negative log-likelihood. Each bounded
parameter is fitted in an unconstrained coordinate ``u`` (:class:`FitParameter`): ``x = lo (hi/lo)^s(u)``
with ``s`` the logistic function where the bounds are positive (log scale), ``lo + (hi - lo) s(u)``
otherwise. The Jacobian of the residuals is exact, by forward-mode differentiation through the stiff
solve (``jax.jacfwd``: one tangent per fitted parameter, cheaper than reverse mode for a handful of
them). The default optimiser is Levenberg-Marquardt on that Jacobian, the natural method for a
least-squares cost; optax's L-BFGS (backtracking line search) and Adam take the gradient ``J^T r``
instead (``method="lbfgs"`` / ``"adam"``). L-BFGS reaches LM's minimum on the test records
(tests/test_identification.py), each of its iterations with a line search's evaluations: LM is the
default, and its Jacobian is the one the covariance needs anyway.
At the end the Gauss-Newton covariance is ``s^2 (J^T J)^-1`` with the residual variance ``s^2 = sum r^2 / (n - p)``.

The rooms: :mod:`~identification.fit.model` (the fitted parameters, the experiments, the residuals
and their Jacobian), :mod:`~identification.fit.lm` (Levenberg-Marquardt),
:mod:`~identification.fit.global_search`, :mod:`~identification.fit.verdicts` (the stop reasons, the
noise test, the status), :mod:`~identification.fit.result` (the result, its covariance and
diagnostics) and :mod:`~identification.fit.driver` (:func:`fit`).
"""

from identification.fit.driver import fit, fit_batch
from identification.fit.global_search import (
    GLOBAL_BETTER,
    GLOBAL_POINTS,
    GLOBAL_REFINE,
    GLOBAL_ROUNDS,
    GLOBAL_SEARCH,
    at_point,
    global_step,
    line_minima,
    scan_points,
    search_if_needed,
)
from identification.fit.lm import (
    COARSE_ABOVE,
    COARSE_FACTOR,
    COST_ATOL,
    MAX_U_STEP,
    LMState,
    check_stop,
    levenberg_marquardt,
    levenberg_marquardt_batch,
)
from identification.fit.model import (
    Experiment,
    FitParameter,
    batched_residual_function,
    canonical,
    check_paths,
    experiment_groups,
    residual_function,
    simulate_experiment,
    with_values,
)
from identification.fit.result import (
    FitResult,
    FitState,
    covariance,
    diagnose,
    finish,
    identifiability_report,
    result_from_state,
    statistics,
    true_value,
)
from identification.fit.verdicts import (
    BUDGET,
    BUDGET_EXHAUSTED,
    CHI2_ALPHA,
    CONVERGED,
    FAILED,
    INTERRUPTED,
    INTERRUPTED_STATUS,
    LOCAL_MINIMUM,
    MODEL_ERROR,
    SIMULATION_FAILED,
    STATIONARY,
    STATUSES,
    Status,
    Stop,
    StopKind,
    noise_test,
    verdict,
)

__all__ = ["BUDGET", "BUDGET_EXHAUSTED", "CHI2_ALPHA", "COARSE_ABOVE", "COARSE_FACTOR", "CONVERGED", "COST_ATOL",
           "Experiment", "FAILED", "FitParameter", "FitResult", "FitState", "GLOBAL_BETTER",
           "GLOBAL_POINTS", "GLOBAL_REFINE", "GLOBAL_ROUNDS", "GLOBAL_SEARCH", "INTERRUPTED",
           "INTERRUPTED_STATUS", "LMState", "LOCAL_MINIMUM", "MAX_U_STEP", "MODEL_ERROR",
           "SIMULATION_FAILED", "STATIONARY", "STATUSES", "Status", "Stop", "StopKind", "at_point",
           "batched_residual_function", "canonical", "check_paths", "check_stop", "covariance", "diagnose",
           "experiment_groups", "finish", "fit", "fit_batch", "global_step", "identifiability_report",
           "levenberg_marquardt", "levenberg_marquardt_batch", "line_minima", "noise_test",
           "residual_function", "result_from_state", "scan_points", "search_if_needed",
           "simulate_experiment", "statistics", "true_value", "verdict", "with_values"]
