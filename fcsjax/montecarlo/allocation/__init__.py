"""Tolerance allocation: the widths of the tolerances that cost least while a percentile of a Monte
Carlo figure stays within a limit (``fcsjax allocate``, :mod:`fcsjax.cli.allocate`).

The problem. Tolerance ``t`` of the file, held at ``r_t`` times its width, costs ``cost_fixed_t +
cost_t / r_t`` (the file's ``cost`` and ``cost_fixed``; 1 and 0 where not given). The allocation
minimises the total over the ratios ``r`` within their bounds (the file's ``width_min`` and
``width_max``, 0.1x and 2x by default, and never so wide that a draw leaves its parameter's physical
bounds) subject to a limit on a percentile of a figure, e.g. ``force_fight_peak_N p99 <= 15 kN``.

Reparameterised samples. ``n`` draws are made once, as standard scores ``z`` (:func:`scores`, the
file's sampling method, correlations and seed); at ratios ``r`` sample ``i`` has variable ``v`` at
``nominal_v + r_t(v) * scale_v * z_iv`` (``nominal * exp(r * sigma * z)`` for a lognormal one), so the
samples move smoothly with the widths and so does the figure of each sample.

Smooth quantile. The percentile is the Harrell-Davis estimate :func:`smooth_quantile`, a weighted
sum of the order statistics with Beta weights: continuous in the samples' figures (a plain empirical
percentile jumps from one order statistic to the next), and its gradient is the weighted sum of the
gradients of the samples it weighs. Its weights fall off fast away from the quantile: for p99 of 1000
samples, the 32 samples next to it carry all but 1e-6 of them, and only those samples are
differentiated.

Per-sample gradients. Every sample is run forward by the Monte Carlo's own chunk program; the
samples that carry the quantile's weight are run again by :func:`fcsjax.montecarlo.programs.
figure_jacobian`, forward mode through the closed loop's stiff solver, which gives each one's figure
and its gradient with respect to every sampled variable; the chain rule through the reparameterised
draws gives ``dQ/dr``.

The search. SLSQP (scipy) over ``log r`` of the allocatable tolerances, from the common-factor
solution: the cost and its gradient are analytic, the constraint ``Q(r) <= L`` is evaluated (with its
gradient) by the Monte Carlo. The answer is SLSQP's point where it meets the limit to 0.1 %, else
the cheapest ratios evaluated that do: never dearer than the common factor where that lies within the bounds. The common factor is
computed first, by Newton's method in ``log c`` on ``Q(c r0) = L`` with all allocatable ratios one
factor ``c``: the baseline the result is compared with, and SLSQP's start. Where the file's widths
break the limit, the figure with every allocatable width at zero (:func:`zero_width_quantile`) is run
first, and a limit it breaks too is refused before any search.

Verification. The allocated tolerance file is written, read back and run by :func:`run_montecarlo`
with another seed; its percentile (the Monte Carlo's own, ``numpy.percentile``) is reported with a
distribution-free 95 % interval (:func:`quantile_interval`).

The rooms: :mod:`~fcsjax.montecarlo.allocation.limit`, :mod:`~fcsjax.montecarlo.allocation.quantiles`,
:mod:`~fcsjax.montecarlo.allocation.figure` (the closed-loop figure), :mod:`~fcsjax.montecarlo.
allocation.search` (:func:`allocate`) and :mod:`~fcsjax.montecarlo.allocation.files`.
"""

from fcsjax.montecarlo.allocation.figure import ClosedLoopFigure
from fcsjax.montecarlo.allocation.files import (
                                                allocated_text,
                                                allocated_toml,
                                                allocation_json,
                                                plot_allocation,
                                                verify,
                                                write_allocation,
)
from fcsjax.montecarlo.allocation.limit import (
                                                FEASIBLE,
                                                FIGURES,
                                                MAGNITUDES,
                                                WEIGHT_MASS,
                                                AllocationError,
                                                Limit,
                                                format_value,
                                                parse_limit,
                                                with_margin,
)
from fcsjax.montecarlo.allocation.quantiles import quantile_interval, quantile_weights, smooth_quantile
from fcsjax.montecarlo.allocation.search import (
                                                Allocation,
                                                Evaluation,
                                                allocate,
                                                costs,
                                                evaluate,
                                                physical_caps,
                                                sample_values,
                                                zero_width_quantile,
)

__all__ = ["FEASIBLE", "FIGURES", "MAGNITUDES", "WEIGHT_MASS", "Allocation", "AllocationError", "ClosedLoopFigure",
           "Evaluation", "Limit", "allocate", "allocated_text", "allocated_toml", "allocation_json", "costs",
           "evaluate", "format_value", "parse_limit", "physical_caps", "plot_allocation", "quantile_interval",
           "quantile_weights", "sample_values", "smooth_quantile", "verify", "with_margin", "write_allocation",
           "zero_width_quantile"]
