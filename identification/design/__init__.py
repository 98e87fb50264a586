"""Optimal input design for a bench test (``fcsjax design-test``): the valve current (a multisine, a
step sequence or their sum) that pins the fitted parameters down, within the bench's current, stroke
and pressure limits.

What is maximised is a criterion of the Fisher information ``M = J^T S^-1 J`` of the record at the
nominal parameters, ``J`` the sensitivity of the sensed channels to the parameters and ``S`` the
sensors' noise: ``D`` (log det M, the default), ``A`` (minus the sum of the parameters' relative
variances, the trace of ``M^-1``), ``E`` (the smallest eigenvalue of M) or ``MV`` (minimax variance:
minus the largest standard error), always on parameters relative to their nominal values (so the
criterion does not depend on the units) or, with ``relative_to = "baseline"``, in units of the
baseline test's standard errors (MV then minimises the worst ratio of an error to the baseline's).

The input is a sum of sines at ``tones`` frequencies spread over the band, each with its own
amplitude and phase, from ``start`` on, and/or a step sequence: ``steps`` levels, each held from its
onset (spread evenly from ``start`` on the record's samples) to the next; the current's peak is held
at the limit by scaling every amplitude and level by one factor (the information grows with the
amplitudes, so the best test uses the whole current), and the stroke and chamber-pressure limits are
penalties on the record. Two stages:

1. **Small-signal search** over every tone's amplitude and phase and every level, from ``starts``
   random starts, on the exact linearisation of the rig about its equilibrium (``jax.jacfwd`` of the
   solver's own vector field): the response of each tone, transient included, is
   ``X e^{j w tau} - e^{A tau} X`` with ``X = (j w I - A)^-1 B``, that of a unit step
   ``C A^-1 (e^{A tau} - I) B + D``, sampled at the record's instants, and ``jax.jacfwd`` in the
   parameters gives their sensitivities. The information is then a quadratic form in the amplitudes,
   and the search (L-BFGS, gradients by ``jax.grad``) costs milliseconds per evaluation.
2. **Refinement through the stiff solver**: the strongest tones of the best start, their amplitudes
   and phases, and every step's level, optimised on the nonlinear record by L-BFGS-B (scipy's, the
   best point it evaluated kept). ``J`` comes from one solve of the record and its forward
   sensitivities (:func:`fcsjax.solve.simulate.simulate_sensitivities`) and the criterion's gradient in
   the input's variables from reverse mode through that solve (its discrete adjoint), at a cost that
   does not grow with the number of tones and levels; the program is traced once per structure
   (:class:`~identification.design.solver.Refinement`) and kept like the solver's. The servovalve's square-root flow law and the check valves make the plant
   nonlinear at test amplitudes (a 1.5 mA multisine's record is 52 % rms off the small-signal one), and the
   criterion the fit will see is the nonlinear one.

The designed and the baseline test (the SPACE file's own scenario input) are then evaluated alike, by
the Jacobian :func:`identification.fit.residual_function` computes for ``fcsjax fit`` of that record:
predicted standard errors (known noise: ``s^2 = 1``), correlations, criterion, and each limit's
margin on the simulated record. A designed test that leaves a limit is scaled down until it does not.

The rooms: :mod:`~identification.design.space` (the design-space file), :mod:`~identification.design.
criteria`, :mod:`~identification.design.waves` (the current and the limits as smooth functions),
:mod:`~identification.design.small_signal` (stage 1), :mod:`~identification.design.solver` (stage 2
and the evaluation), :mod:`~identification.design.run` (:func:`design_test`),
:mod:`~identification.design.output` and :mod:`~identification.design.verification`.
"""

from identification.design.criteria import CRITERION_DEFINITIONS, criterion
from identification.design.output import (
                                          design_json,
                                          interrupted_json,
                                          plot_design,
                                          scenario_toml,
                                          write_design_outputs,
                                          write_interrupted_outputs,
)
from identification.design.run import STAGES, DesignResult, DesignState, design_test, noise_sigmas
from identification.design.small_signal import linear_basis, small_signal_search, step_basis
from identification.design.solver import TestReport, evaluate, limit_margins, refine
from identification.design.space import (
                                          CRITERIA,
                                          INPUT_TYPES,
                                          SHARPNESS,
                                          DesignError,
                                          DesignStopped,
                                          Limits,
                                          Space,
                                          load_space,
                                          space_from_table,
                                          step_grid,
                                          tone_grid,
)
from identification.design.verification import Verification, verification_json, verify

__all__ = ["CRITERIA", "CRITERION_DEFINITIONS", "INPUT_TYPES", "SHARPNESS", "STAGES", "DesignError", "DesignResult",
           "DesignState", "DesignStopped", "Limits", "Space", "TestReport", "Verification", "criterion", "design_json",
           "design_test", "evaluate", "interrupted_json", "limit_margins", "linear_basis", "load_space",
           "noise_sigmas", "plot_design", "refine", "scenario_toml", "small_signal_search", "space_from_table",
           "step_basis", "step_grid", "tone_grid", "verification_json", "verify", "write_design_outputs",
           "write_interrupted_outputs"]
