"""Servovalve acceptance tests: fit the EHSV to its static bench curves (``fcsjax fit-valve``,
:mod:`fcsjax.cli.fit_valve`).

::

    fcsjax fit-valve [--flow-gain F.csv] [--pressure-gain P.csv] [--leakage L.csv] [--flow-vs-dp D.csv]
                     [--frequency-response FR.csv] --supply-psi 2980 --rated-current-ma 25 [--flow-gain-dp-psi 1000]
                     [--tare-leakage-lpm 0.64] [--return-psi 0] --out DIR

Curves (any subset of the four static tests of SAE ARP490, each a CSV of two columns in the order the
bench recorded them, the current swept up and down; the headers name the units, as ``current [mA]``
or ``current_A``, any unit of the right kind that :mod:`fcsjax.physics.units` knows):

- flow gain: ``current``, ``flow``: no-load control flow, ports joined, at ``--flow-gain-dp-psi``;
- pressure gain: ``current``, ``load_pressure``: P_A - P_B with both ports blocked, at the supply;
- internal leakage: ``current``, ``flow`` (or ``leakage``): supply-to-return flow, ports blocked,
  including the bench's constant tare ``--tare-leakage-lpm`` (given, not fitted: the floor of the
  curve is the tare plus the pilot flow, and the two cannot be told apart from one curve);
- flow versus valve pressure drop: ``valve_pressure_drop``, ``flow``: no-load flow at rated current
  (its points may exceed ``--supply-psi``: that test raises the supply with the drop).

Model: each point is a steady state of the project's EHSV equations under that test's boundary
conditions (:mod:`fcsjax.analysis.valve_static`). Fitted: the metering ``area_gradient``, the land ``lap``,
the ``radial_clearance`` (land leakage), the ``pilot_leak_area`` (pilot-stage flow), the
``null_bias``, and per current-swept curve a hysteresis width: the model itself has no hysteresis, so
each sweep is fitted at the current offset by half the width against the sweep's direction
(``i - sign(di/dt) h / 2``, the lag of a torque motor's magnetic hysteresis). Fitting the curves
through both sweeps without it would smear the steep pressure-gain curve (the real valve's hysteresis,
about 0.9 mA, is wider than its whole +-40 % pressure range) and bias the clearance and the pressure
gain. The model is then the mid-curve between the sweeps.

Identifiability of the first-stage static gain: the second stage's areas depend on the spool position
``x_v = Ks (i + i_bias)`` only through ``w Ks`` (flow per current), ``lap / Ks`` and
``radial_clearance / Ks`` (currents) - an exact scaling symmetry of the static curves, broken only
where the spool reaches its end stops. A valve whose flow curve stays linear to rated current does not
reach them, so Ks is fixed, not fitted: the torque constant is set so that rated current opens the
spool by ``--rated-opening-mm`` (default 0.25 mm, the default valve's 83 % of its 0.3 mm stroke), the
feedback geometry and the stroke keep their values. ``--fit-static-gain`` fits the torque constant
too, for a valve whose flow curve saturates at the stroke; the fit then reports the correlation. The
discharge coefficient (only ``cd w`` is seen) and the fluid are fixed at the parameter tree's values.

Sign conventions differ between benches and tests (positive current may give negative flow): the
polarity of the flow-gain and pressure-gain curves is detected from the sign of the correlation of
the measured quantity with current, and reported; the model's outputs are multiplied by it. The
flow-versus-drop test's current is plus or minus rated current, the sign that makes its flow meter
agree with the flow-gain test's polarity (the same bench), or plus where no flow-gain curve is given.

Fit: residuals ``(model - measured) / sigma_c`` per curve, Levenberg-Marquardt on the exact Jacobian
(``jax.jacfwd``) in the bounded coordinates of :class:`identification.fit.FitParameter`, twice: first
with sigma_c = 2 % of the curve's range, then with sigma_c = each curve's rms residual (the maximum
likelihood weights when each curve has its own noise level). Standard errors are the Gauss-Newton
ones; with residuals correlated along a curve (hysteresis, quantisation of the bench's export) they
are lower bounds.

Outputs (written in a temporary folder beside DIR, moved in at the end): ``valve_fit.json`` (the
acceptance figures, the parameters with standard errors, rms per curve in the curve's own unit,
polarity, hysteresis, correlations, identifiability), ``<curve>_model.csv`` (measured and model per
point), ``<curve>.png`` (model on measurement) and ``valve_parameters.toml`` (the default parameter
tree, or ``--parameters``, with both actuators' EHSV replaced by the fitted one), which scenario files
load as ``simulation.parameters``.

What the curves support (:func:`~identification.valve.fit.check_curves`): each figure needs the curve
that defines it (:data:`~identification.valve.fit.FIGURE_CURVES`); without it the figure is None (JSON
null) with the reason in ``not_determined``. A curve on one side of null is refused where its figure
is read at null (pressure gain: the slope from -40 % to +40 % of supply; null leakage: the peak), and
fitted with a warning where it is a slope away from null (flow gain, rated flow): the other side's gain
is then not measured, and without a curve through null neither is the null current (one side sees
only ``null_bias + lap / Ks``: the lap is held, the null bias fitted as that sum).

The dynamic test (``--frequency-response``, :mod:`~identification.valve.dynamic`): the amplitude
ratio (dB, relative to the static value) and phase (deg) of the spool or no-load flow against current;
fitted to the valve's own linearised response (:mod:`fcsjax.analysis.valve_dynamic`):
``pilot_natural_frequency``, the pilot damping (``pilot_flow_pressure`` set from it) and
``pilot_flow_gain``. It is fitted first, the static curves (if any) then on the EHSV with its result.

The room: :mod:`~identification.valve.curves` (reading the curves, the test conditions),
:mod:`~identification.valve.features` (what the data say without the model),
:mod:`~identification.valve.fit` (the model fit, synthetic curves),
:mod:`~identification.valve.dynamic` (the frequency response: reading, fit, synthetic response) and
:mod:`~identification.valve.output` (the files).
"""

from identification.valve.curves import (
                                         COLUMNS,
                                         CURVES,
                                         FLOW_GAIN,
                                         FLOW_VS_DP,
                                         LEAKAGE,
                                         LPM,
                                         MA,
                                         MIN_POINTS,
                                         PRESSURE_GAIN,
                                         PSI,
                                         SWEPT,
                                         Conditions,
                                         Curve,
                                         ValveDataError,
                                         read_curve,
                                         write_curve_csv,
)
from identification.valve.dynamic import (
                                         UNITS as DYNAMIC_PARAMETER_UNITS,
                                         DynamicFit,
                                         FrequencyResponse,
                                         fit_frequency_response,
                                         read_frequency_response,
                                         synthetic_frequency_response,
                                         write_frequency_response_csv,
)
from identification.valve.features import (
                                         flow_one_sided,
                                         leakage_peak,
                                         leakage_without_peak,
                                         null_and_hysteresis,
                                         polarity,
                                         pressure_through_null,
                                         sweep_direction,
)
from identification.valve.fit import FIGURE_CURVES, FIGURES, ValveFit, check_curves, fit_valve, synthetic_curves
from identification.valve.output import parameter_file_text, plot_curve, result_json, write_model_csv, write_outputs

__all__ = [
    "DYNAMIC_PARAMETER_UNITS", "DynamicFit", "FrequencyResponse", "fit_frequency_response", "read_frequency_response",
    "synthetic_frequency_response", "write_frequency_response_csv",
    "COLUMNS", "CURVES", "FIGURE_CURVES", "FIGURES", "FLOW_GAIN", "FLOW_VS_DP", "LEAKAGE", "LPM", "MA", "MIN_POINTS",
    "PRESSURE_GAIN", "PSI", "SWEPT", "Conditions", "Curve", "ValveDataError", "ValveFit", "check_curves", "fit_valve",
    "flow_one_sided", "leakage_peak", "leakage_without_peak", "null_and_hysteresis", "parameter_file_text",
    "plot_curve", "polarity", "pressure_through_null", "read_curve", "result_json", "sweep_direction",
    "synthetic_curves", "write_curve_csv", "write_model_csv", "write_outputs",
]
