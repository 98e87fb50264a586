"""The valve's model fit: each point a steady state of the EHSV equations under its test's boundary
conditions (:mod:`fcsjax.analysis.valve_static`), Levenberg-Marquardt on the exact Jacobian, twice
(see :mod:`identification.valve`); and synthetic curves made by the model from known parameters."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np

from fcsjax.physics import units
from identification.valve.curves import (
    COLUMNS,
    CURVES,
    FLOW_GAIN,
    FLOW_VS_DP,
    LEAKAGE,
    LPM,
    MA,
    PRESSURE_GAIN,
    SWEPT,
    Conditions,
    Curve,
    ValveDataError,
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

_UNITS = dict(area_gradient="m", lap="m", radial_clearance="m", pilot_leak_area="m^2", null_bias="A",
              torque_constant="N m/A")


@dataclasses.dataclass(frozen=True)
class _Spec:
    """Everything static of one fit (hashable: the jitted residuals are compiled once per structure)."""

    kinds: tuple
    fitted: tuple  # FitParameter, the Ehsv fields first, then the hysteresis widths
    ehsv: object
    fluid: object
    cond: Conditions
    polarity: tuple  # per kind
    fvd_current: float

    @property
    def names(self) -> tuple:
        return tuple(fp.name for fp in self.fitted)


def _ehsv_with(spec: _Spec, values: dict):
    import equinox as eqx

    names = [n for n in values if n in _UNITS]
    if not names:
        return spec.ehsv
    return eqx.tree_at(lambda t: [getattr(t, n) for n in names], spec.ehsv, [values[n] for n in names])


def _predict(spec: _Spec, kind: str, values: dict, x, direction, hysteresis: bool = True):
    """Model of curve ``kind`` at the points ``x`` (SI), in the measured sign convention."""
    from fcsjax.analysis import valve_static as vs

    e, fl, c = _ehsv_with(spec, values), spec.fluid, spec.cond
    pol = spec.polarity[spec.kinds.index(kind)]
    if kind == FLOW_VS_DP:
        return pol * vs.flow_vs_pressure_drop_curve(e, fl, spec.fvd_current, x, c.return_pressure)
    h = values.get(f"hysteresis_{kind}", 0.0) if hysteresis else 0.0
    i = x - 0.5 * h * direction
    if kind == FLOW_GAIN:
        return pol * vs.flow_gain_curve(e, fl, i, c.flow_gain_dp, c.return_pressure)
    if kind == PRESSURE_GAIN:
        return pol * vs.pressure_gain_curve(e, fl, i, c.supply, c.return_pressure)
    return vs.internal_leakage_curve(e, fl, i, c.supply, c.return_pressure) + c.tare


def _values(spec: _Spec, u):
    return {fp.name: fp.to_x(u[k]) for k, fp in enumerate(spec.fitted)}


def _residuals(u, sigma, data, spec: _Spec):
    import jax.numpy as jnp

    values = _values(spec, u)
    return jnp.concatenate([(_predict(spec, k, values, data[k][0], data[k][2]) - data[k][1]) / sigma[j]
                            for j, k in enumerate(spec.kinds)])


def _jitted():
    """The jitted residual functions (built once per process)."""
    global _JIT
    if _JIT is None:
        import jax
        import jax.numpy as jnp

        def value_jac(u, sigma, data, spec):
            def f(v):
                r = _residuals(v, sigma, data, spec)
                return r, r

            jac, r = jax.jacfwd(f, has_aux=True)(u)
            return r, jnp.all(jnp.isfinite(r)) & jnp.all(jnp.isfinite(jac)), jac

        def predict(u, data, spec, hysteresis):
            values = _values(spec, u)
            return {k: _predict(spec, k, values, data[k][0], data[k][2], hysteresis) for k in spec.kinds}

        def figures(u, spec):
            from fcsjax.analysis import valve_static as vs

            e, fl, c = _ehsv_with(spec, _values(spec, u)), spec.fluid, spec.cond
            return jnp.stack([
                jnp.abs(vs.flow_gain(e, fl, c.flow_gain_dp, c.return_pressure, c.linear_range)) * MA / LPM,
                vs.rated_flow(e, fl, c.flow_gain_dp, c.return_pressure) / LPM,
                vs.null_leakage(e, fl, c.supply, c.return_pressure) / LPM,
                vs.pressure_gain(e, fl, c.supply, c.return_pressure) * MA / 1e5,
            ])

        _JIT = dict(
            value_jac=jax.jit(value_jac, static_argnames="spec"),
            predict=jax.jit(predict, static_argnames=("spec", "hysteresis")),
            figures=jax.jit(figures, static_argnames="spec"),
            figures_jac=jax.jit(jax.jacfwd(figures), static_argnames="spec"),
        )
    return _JIT


_JIT = None
FIGURES = ("flow_gain_lpm_per_ma", "rated_flow_lpm", "null_leakage_lpm", "pressure_gain_bar_per_ma")
FIGURE_CURVES = dict(flow_gain_lpm_per_ma=FLOW_GAIN, rated_flow_lpm=FLOW_GAIN, null_leakage_lpm=LEAKAGE,
                     pressure_gain_bar_per_ma=PRESSURE_GAIN)
"""The test curve that defines each acceptance figure (ARP490): a figure is reported only with its curve."""
OPTIONS = {FLOW_GAIN: "--flow-gain", PRESSURE_GAIN: "--pressure-gain", LEAKAGE: "--leakage", FLOW_VS_DP: "--flow-vs-dp"}
_FIGURE_NEEDS = dict(flow_gain_lpm_per_ma=("area_gradient", "lap"), rated_flow_lpm=("area_gradient",),
                     null_leakage_lpm=("area_gradient", "radial_clearance", "pilot_leak_area"),
                     pressure_gain_bar_per_ma=("radial_clearance", "lap"))


@dataclasses.dataclass
class ValveFit:
    """Result of :func:`fit_valve` (SI unless a name says otherwise)."""

    names: list
    estimates: np.ndarray
    initial: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    std_errors: np.ndarray
    correlation: np.ndarray
    figures: dict  # FIGURES -> value, None where not determined (see not_determined)
    figure_std_errors: dict  # FIGURES -> value, None where not determined
    rms: dict  # kind -> rms residual in the curve's own unit
    sigma: dict  # kind -> the weight used, SI
    polarity: dict
    hysteresis_measured: dict  # kind -> A
    null_current_measured: float | None  # A, from the data; None where no curve passes through null
    model: dict  # kind -> model at the data points (SI, measured convention, with hysteresis)
    mid_curve: dict  # kind -> (x, model without hysteresis) on a grid
    ehsv: object  # the fitted Ehsv
    fixed: dict  # name -> (value, unit) of the fixed EHSV parameters worth reporting
    spec: object
    curves: dict
    cost_initial: float
    cost_final: float
    iterations: int
    converged: bool
    stopped: str
    identifiability: list
    wall_s: float
    fvd_current: float
    unfitted: dict  # figure -> parameters it needs that no curve determined
    not_determined: dict = dataclasses.field(default_factory=dict)  # figure or null_current* -> why it is None
    warnings: list = dataclasses.field(default_factory=list)  # what the curves cannot determine (check_curves)
    one_sided: tuple = ()  # the curves on one side of null (fitted, with a warning)
    dynamic: object = None  # identification.valve.dynamic.DynamicFit of --frequency-response, or None

    def parameters(self) -> dict:
        return {n: dict(estimate=float(x), unit=_unit(n), std_error=float(s), initial=float(i), lower=float(lo),
                        upper=float(hi))
                for n, x, s, i, lo, hi in zip(self.names, self.estimates, self.std_errors, self.initial, self.lower,
                                              self.upper)}


def _unit(name: str) -> str:
    return "A" if name.startswith("hysteresis_") else _UNITS[name]


def _ma(x) -> str:
    return f"{x / MA:.4g} mA"


def check_curves(curves: dict, cond: Conditions, lap: float = 0.0) -> list[str]:
    """Check that each curve supports its figure; returns the warnings (one line each) of what the curves
    cannot determine, raises :class:`ValveDataError` (one line) for a curve that supports nothing.

    A figure read at null needs its curve through null: a pressure-gain curve that does not reach both
    -40 % and +40 % of supply, or an internal-leakage curve without its null peak (its currents on one
    side of null), is refused. A slope away from null can be read on one side: a one-sided flow-gain
    curve is fitted, with a warning that the other side's gain (the symmetry) and, unless another curve
    passes through null, the null current are not determined. ``lap`` (m) is the value the lap is held
    at then, for the message. Also checks the polarity of the flow- and pressure-gain curves."""
    if PRESSURE_GAIN in curves:
        c = curves[PRESSURE_GAIN]
        if not pressure_through_null(c, cond.supply):
            to = lambda v: units.from_si(v, COLUMNS[PRESSURE_GAIN][1].si_unit, c.y_unit)  # noqa: E731
            raise ValveDataError(
                f"{c.path}: the pressure-gain curve does not pass through null: its load pressure goes from "
                f"{to(np.min(c.y)):.4g} to {to(np.max(c.y)):.4g} {c.y_unit}, and the pressure gain is the slope from "
                f"-40 % to +40 % of the supply ({to(-0.4 * cond.supply):.4g} to {to(0.4 * cond.supply):.4g} "
                f"{c.y_unit}); a curve from one side of null cannot give it")
    if LEAKAGE in curves:
        c = curves[LEAKAGE]
        shape = leakage_without_peak(c, sweep_direction(c.x))
        if shape is not None:
            lo, hi = np.min(c.x), np.max(c.x)
            raise ValveDataError(
                f"{c.path}: the internal-leakage curve shows no null peak: its leakage {shape} over currents "
                f"{_ma(lo)} to {_ma(hi)}, as on one side of null; the null leakage is the peak at null and cannot "
                "be read without it")
    for k in (FLOW_GAIN, PRESSURE_GAIN):
        if k in curves:
            polarity(curves[k])
    warnings = []
    if FLOW_GAIN in curves and flow_one_sided(curves[FLOW_GAIN]):
        c = curves[FLOW_GAIN]
        sign = "positive" if np.mean(c.y) > 0 else "negative"
        w = (f"{c.path}: the flow-gain curve lies on one side of null (currents {_ma(np.min(c.x))} to "
             f"{_ma(np.max(c.x))}, {sign} flow only): fitted with the model's symmetric lands; not determined: the "
             "other side's gain and rated flow (the gain symmetry: the figures assume it)")
        if not set(curves) & {PRESSURE_GAIN, LEAKAGE}:
            w += (", and the null current (one side sees only the null bias plus the lap over the static gain: the "
                  f"lap is held at {lap * 1e6:.4g} um, the null bias fitted as their sum)")
        warnings.append(w)
    return warnings


def _through_null(curves: dict) -> set:
    """The swept curves that pass through the valve's null (after :func:`check_curves`)."""
    return {k for k in curves if k in SWEPT and not (k == FLOW_GAIN and flow_one_sided(curves[k]))}


def _starts(curves: dict, cond: Conditions, e0, fluid) -> tuple[dict, dict, dict, float | None]:
    """Starting values from the data, the measured hysteresis per curve, directions, null current (None
    where no curve passes through null)."""
    ks = cond.rated_opening / cond.rated_current
    rho, cd = float(fluid.density), float(e0.cd)
    ir = cond.rated_current
    dirs = {k: (sweep_direction(c.x) if k in SWEPT else np.zeros(c.n)) for k, c in curves.items()}
    hyst, nulls = {}, []
    start: dict = {}
    if PRESSURE_GAIN in curves:
        c = curves[PRESSURE_GAIN]
        i0, h = null_and_hysteresis(c, dirs[PRESSURE_GAIN], 0.4 * cond.supply)
        hyst[PRESSURE_GAIN] = h
        nulls.append(i0)
    extrapolated = None
    if FLOW_GAIN in curves:
        c = curves[FLOW_GAIN]
        i0, h = null_and_hysteresis(c, dirs[FLOW_GAIN], 0.4 * np.max(np.abs(c.y)))
        hyst[FLOW_GAIN] = h
        if flow_one_sided(c):  # its zero crossing lies outside the data: a starting value, not a measurement
            extrapolated = i0
        else:
            nulls.append(i0)
    leak = None
    if LEAKAGE in curves:
        leak = leakage_peak(curves[LEAKAGE], dirs[LEAKAGE])
        hyst[LEAKAGE] = leak[3]
        if not nulls:
            nulls.append(leak[0])
    i_null = float(np.mean(nulls)) if nulls else (extrapolated if extrapolated is not None else 0.0)
    start["null_bias"] = float(np.clip(-i_null, -0.15 * ir, 0.15 * ir))
    w = None
    if FLOW_GAIN in curves:
        c = curves[FLOW_GAIN]
        m = np.abs(c.x - i_null) <= cond.linear_range * ir
        if m.sum() < 3:  # a one-sided curve far from its extrapolated null
            m = np.abs(c.x - c.x[np.argmin(np.abs(c.x - i_null))]) <= cond.linear_range * ir
        if m.sum() >= 3:
            slope = abs(np.polyfit(c.x[m], c.y[m], 1)[0])
            w = slope / (cd * ks * math.sqrt(cond.flow_gain_dp / rho))
    if w is None and FLOW_VS_DP in curves:
        c = curves[FLOW_VS_DP]
        w = float(np.median(np.abs(c.y) / np.sqrt(c.x / rho))) / (cd * ks * ir)
    cr = None
    if PRESSURE_GAIN in curves:
        c, d = curves[PRESSURE_GAIN], dirs[PRESSURE_GAIN]
        sign = 1.0 if np.corrcoef(c.x, c.y)[0, 1] > 0 else -1.0
        widths = []
        for m in (d > 0, d < 0) if (d > 0).sum() >= 3 and (d < 0).sum() >= 3 else (np.ones(c.n, bool),):
            yy, ii = sign * c.y[m], c.x[m]
            band = np.abs(yy) <= 0.4 * cond.supply
            if band.sum() >= 3 and np.ptp(yy[band]) > 0:
                widths.append(abs(np.polyfit(yy[band], ii[band], 1)[0]) * 0.8 * cond.supply)
        widths = [float(np.mean(widths))] if widths else []
        if widths and widths[0] > 0:
            cr = ks * widths[0] / 0.58 * math.log(2.0)  # +-40 % of supply spans 0.58 land widths
    if leak is not None:
        _, peak, floor, _ = leak
        null_leak = max(peak - floor, 1e-3 * max(peak, 1e-12))
        if w is None:
            w = float(e0.area_gradient)
        if cr is None:
            cr = null_leak / (2.0 * cd * w * math.sqrt(cond.supply / rho))
        pilot = floor - cond.tare
        start["pilot_leak_area"] = max(pilot, 0.02 * null_leak) / (cd * math.sqrt(2.0 * cond.supply / rho))
    start["area_gradient"] = float(w) if w is not None else float(e0.area_gradient)
    start["radial_clearance"] = float(cr) if cr is not None else float(e0.radial_clearance)
    start["lap"] = 0.0
    return start, hyst, dirs, (i_null if nulls else None)


def _fit_parameters(curves: dict, cond: Conditions, start: dict, hyst: dict, e0) -> list:
    """The FitParameters this set of curves determines (:mod:`identification.valve`)."""
    from identification.fit import FitParameter

    have = set(curves)
    ir, x_r = cond.rated_current, cond.rated_opening
    through_null = _through_null(curves)
    out = []
    if have & {FLOW_GAIN, FLOW_VS_DP, LEAKAGE}:
        w = start["area_gradient"]
        out.append(FitParameter("area_gradient", w, w / 20.0, w * 20.0))
    if through_null:  # one side of null sees only null_bias + lap / Ks: the lap needs a curve through null
        out.append(FitParameter("lap", start["lap"], -0.2 * x_r, 0.2 * x_r))
    if have & {PRESSURE_GAIN, LEAKAGE}:
        c = start["radial_clearance"]
        out.append(FitParameter("radial_clearance", c, c / 30.0, c * 30.0))
    if LEAKAGE in have:
        a = start["pilot_leak_area"]
        out.append(FitParameter("pilot_leak_area", a, 0.0, 50.0 * a))
    if have & set(SWEPT):
        lim = min(0.2 * ir, 0.01)
        out.append(FitParameter("null_bias", float(np.clip(start["null_bias"], -0.9 * lim, 0.9 * lim)), -lim, lim))
    if cond.fit_static_gain:
        kt = float(e0.torque_constant)
        out.append(FitParameter("torque_constant", kt, kt / 5.0, kt * 5.0))
    if cond.hysteresis:
        for k in SWEPT:
            if k in have:
                h = float(np.clip(hyst.get(k, 0.0), 0.01 * ir, 0.3 * ir))
                out.append(FitParameter(f"hysteresis_{k}", h, 0.0, 0.4 * ir))
    return out


def _lm(value_jac, u0, max_iterations, rtol, progress):
    """identification.fit's Levenberg-Marquardt. Returns ``(u, history, stopped)`` (an identification.fit.Stop)."""
    from identification.fit import levenberg_marquardt

    u, history, stopped, _ = levenberg_marquardt(value_jac, u0, max_iterations, rtol, 1e-10, progress)
    return u, history, stopped


def fit_valve(curves: dict, cond: Conditions, *, ehsv=None, fluid=None, max_iterations: int = 100,
              rtol: float = 1e-10, passes: int = 2, progress: Callable | None = None,
              frequency_response=None) -> ValveFit:
    """Fit the EHSV to the static curves ``{kind: Curve}`` measured under ``cond`` (see
    :mod:`identification.valve`), and its pilot stage's dynamics to ``frequency_response`` (an
    :class:`identification.valve.dynamic.FrequencyResponse`, or None; either may be given alone).

    The two are separate least-squares problems: the normalised frequency response does not see the
    metering lands, the static curves do not see the pilot's dynamics (only its end-stop balance, where
    the spool reaches its stops). The frequency response is fitted first
    (:func:`~identification.valve.dynamic.fit_frequency_response`), the static curves then on the EHSV
    with the fitted dynamics; ``dynamic`` holds its result.

    ``ehsv`` and ``fluid`` (default: the parameter tree's defaults) give the fixed parameters; the
    rated current comes from ``cond`` and the torque constant from ``cond.rated_opening``.

    Only the figures whose curves are given are reported (``figures[f]`` None, and ``not_determined[f]``
    the reason, for the others); :func:`check_curves` refuses a curve from one side of null where its
    figure is read at null, and returns the warnings (``warnings``) of a one-sided flow-gain curve.
    """
    import jax
    import jax.numpy as jnp

    from fcsjax.physics.params import Ehsv, Fluid
    from identification.fit import covariance, identifiability_report

    t0 = time.perf_counter()
    kinds = tuple(k for k in CURVES if k in curves)
    if not kinds and frequency_response is None:
        raise ValveDataError("no curve given: name at least one of --flow-gain, --pressure-gain, --leakage, "
                             "--flow-vs-dp, --frequency-response")
    if not kinds and cond.fit_static_gain:
        raise ValveDataError("--fit-static-gain needs a static curve (--flow-gain, --pressure-gain, --leakage or "
                             "--flow-vs-dp): the normalised frequency response does not see the static gain")
    e = Ehsv() if ehsv is None else ehsv
    fluid = Fluid() if fluid is None else fluid
    cond.check(float(e.spool_stroke))
    dynamic = None
    if frequency_response is not None:
        from identification.valve.dynamic import fit_frequency_response

        dynamic = fit_frequency_response(frequency_response, cond, ehsv=e, fluid=fluid, max_iterations=max_iterations,
                                         passes=passes, progress=progress)
        e = dynamic.ehsv
    rb = float(e.flapper_length) + float(e.feedback_length)
    kt = cond.rated_opening / cond.rated_current * rb * float(e.feedback_spring)
    e0 = dataclasses.replace(e, rated_current=float(cond.rated_current), torque_constant=kt)
    e0 = jax.tree.map(float, e0)
    fluid = jax.tree.map(float, fluid)
    if not kinds:
        return _dynamic_only(dynamic, cond, e0, fluid, rb, t0)

    warnings = check_curves(curves, cond, float(e0.lap))
    one_sided = tuple(k for k in kinds if k in SWEPT and k not in _through_null(curves))
    pol = {}
    for k in kinds:
        pol[k] = polarity(curves[k]) if k in (FLOW_GAIN, PRESSURE_GAIN) else 1.0
    fvd_current = cond.rated_current
    if FLOW_VS_DP in curves:
        flow_sign = 1.0 if np.mean(curves[FLOW_VS_DP].y) >= 0 else -1.0
        meter = pol.get(FLOW_GAIN, 1.0)
        pol[FLOW_VS_DP] = meter
        fvd_current = flow_sign * meter * cond.rated_current
    start, hyst, dirs, i_null = _starts(curves, cond, e0, fluid)
    fitted = _fit_parameters(curves, cond, start, hyst, e0)
    spec = _Spec(kinds, tuple(fitted), e0, fluid, cond, tuple(pol[k] for k in kinds), float(fvd_current))
    data = {k: (jnp.asarray(curves[k].x), jnp.asarray(curves[k].y), jnp.asarray(dirs[k])) for k in kinds}
    fns = _jitted()

    u = jnp.asarray([fp.to_u(fp.initial) for fp in fitted])
    sigma = np.asarray([0.02 * max(np.ptp(curves[k].y), 1e-300) for k in kinds])
    history, iterations, stopped = [], 0, ""
    cost_initial = None
    for _ in range(max(1, passes)):
        sig = jnp.asarray(sigma)
        u, hist, stopped = _lm(lambda v: fns["value_jac"](v, sig, data, spec), u, max_iterations, rtol, progress)
        if cost_initial is None:
            cost_initial = hist[0] if hist else float("nan")
        history += hist
        iterations += len(hist)
        pred = fns["predict"](u, data, spec, True)
        rms_si = np.asarray([float(np.sqrt(np.mean((np.asarray(pred[k]) - curves[k].y) ** 2))) for k in kinds])
        sigma = np.maximum(rms_si, 1e-9 * np.asarray([max(np.ptp(curves[k].y), 1e-300) for k in kinds]))
    sig = jnp.asarray(sigma)
    r, ok, jac = (np.asarray(a) for a in fns["value_jac"](u, sig, data, spec))
    x = np.asarray([float(fp.to_x(u[j])) for j, fp in enumerate(fitted)])
    dxdu = np.asarray([float(jax.grad(fp.to_x)(u[j])) for j, fp in enumerate(fitted)])
    jac_x = jac / np.where(np.abs(dxdu) > 0, dxdu, 1e-300)
    n, p = r.size, x.size
    s2 = float(r @ r) / max(n - p, 1)
    cov, se, corr = covariance(jac_x, x, s2)
    names = [fp.name for fp in fitted]

    fig = np.asarray(fns["figures"](u, spec))
    fig_se = np.full(len(FIGURES), np.nan)
    if np.all(np.isfinite(cov)):
        jf = np.asarray(fns["figures_jac"](u, spec)) / np.where(np.abs(dxdu) > 0, dxdu, 1e-300)
        fig_se = np.sqrt(np.clip(np.einsum("ij,jk,ik->i", jf, cov, jf), 0.0, None))
    model = {k: np.asarray(v) for k, v in pred.items()}
    mid = {}
    for k in kinds:
        c = curves[k]
        grid = np.linspace(np.min(c.x), np.max(c.x), 401)
        gdata = {kk: (jnp.asarray(grid), jnp.zeros(1), jnp.zeros(grid.size)) for kk in kinds}
        mid[k] = (grid, np.asarray(fns["predict"](u, gdata, spec, False)[k]))
    rms = {}
    for k in kinds:
        c = curves[k]
        rms[k] = float(units.from_si(float(np.sqrt(np.mean((model[k] - c.y) ** 2))), COLUMNS[k][1].si_unit, c.y_unit))
    values = dict(zip(names, x))
    e_fit = jax.tree.map(float, _ehsv_with(spec, values))
    fixed = {"torque_constant": (float(e_fit.torque_constant), "N m/A"),
             "static_gain": (float(e_fit.torque_constant) / (rb * float(e_fit.feedback_spring)), "m/A"),
             "rated_current": (float(e_fit.rated_current), "A"), "cd": (float(e_fit.cd), "1"),
             "spool_stroke": (float(e_fit.spool_stroke), "m"), "tare_leakage": (cond.tare, "m^3/s")}
    for name in ("area_gradient", "lap", "radial_clearance", "pilot_leak_area", "null_bias"):
        if name not in values:
            fixed[name] = (float(getattr(e_fit, name)), _UNITS[name])
    if "torque_constant" in values:
        fixed.pop("torque_constant")
    not_determined = {f: f"no {k.replace('_', '-')} curve given ({OPTIONS[k]})" for f, k in FIGURE_CURVES.items()
                      if k not in curves}
    if not _through_null(curves):
        why = ("the flow-gain curve lies on one side of null" if FLOW_GAIN in one_sided else
               "no flow-gain, pressure-gain or leakage curve")
        not_determined["null_current_ma"] = f"no curve passes through null ({why})"
        not_determined["null_current_measured_ma"] = not_determined["null_current_ma"]
    unfitted = {f: [n for n in need if n not in values] for f, need in _FIGURE_NEEDS.items() if f not in not_determined}
    unfitted = {f: v for f, v in unfitted.items() if v}
    figures = {f: (None if f in not_determined else float(v)) for f, v in zip(FIGURES, fig)}
    figure_se = {f: (None if f in not_determined else float(v)) for f, v in zip(FIGURES, fig_se)}
    from identification.fit import STATIONARY

    converged = stopped.kind == STATIONARY
    return ValveFit(
        names=names, estimates=x, initial=np.asarray([fp.initial for fp in fitted]),
        lower=np.asarray([fp.lower for fp in fitted]), upper=np.asarray([fp.upper for fp in fitted]),
        std_errors=se, correlation=corr, figures=figures, figure_std_errors=figure_se, rms=rms,
        sigma=dict(zip(kinds, map(float, sigma))),
        polarity=pol, hysteresis_measured=hyst, null_current_measured=i_null, model=model, mid_curve=mid, ehsv=e_fit,
        fixed=fixed, spec=spec, curves=curves, cost_initial=float(cost_initial), cost_final=0.5 * float(r @ r),
        iterations=iterations, converged=converged, stopped=stopped.message,
        identifiability=identifiability_report(names, x, se, corr), wall_s=time.perf_counter() - t0,
        fvd_current=float(fvd_current), unfitted=unfitted, not_determined=not_determined, warnings=warnings,
        one_sided=one_sided, dynamic=dynamic,
    )


def _dynamic_only(dynamic, cond: Conditions, e0, fluid, rb: float, t0: float) -> ValveFit:
    """The :class:`ValveFit` of a frequency response without static curves: no static parameter fitted,
    every static figure not determined."""
    spec = _Spec((), (), e0, fluid, cond, (), float(cond.rated_current))
    why = "no static curve given (--flow-gain, --pressure-gain, --leakage, --flow-vs-dp)"
    nd = {f: f"no {k.replace('_', '-')} curve given ({OPTIONS[k]})" for f, k in FIGURE_CURVES.items()}
    nd["null_current_ma"] = nd["null_current_measured_ma"] = why
    fixed = {"torque_constant": (float(e0.torque_constant), "N m/A"),
             "static_gain": (float(e0.torque_constant) / (rb * float(e0.feedback_spring)), "m/A"),
             "rated_current": (float(e0.rated_current), "A"), "cd": (float(e0.cd), "1"),
             "spool_stroke": (float(e0.spool_stroke), "m"), "tare_leakage": (cond.tare, "m^3/s")}
    for name in ("area_gradient", "lap", "radial_clearance", "pilot_leak_area", "null_bias"):
        fixed[name] = (float(getattr(e0, name)), _UNITS[name])
    empty = np.zeros(0)
    return ValveFit(
        names=[], estimates=empty, initial=empty, lower=empty, upper=empty, std_errors=empty,
        correlation=np.zeros((0, 0)), figures=dict.fromkeys(FIGURES), figure_std_errors=dict.fromkeys(FIGURES),
        rms={}, sigma={}, polarity={}, hysteresis_measured={}, null_current_measured=None, model={}, mid_curve={},
        ehsv=e0, fixed=fixed, spec=spec, curves={}, cost_initial=dynamic.cost_initial, cost_final=dynamic.cost_final,
        iterations=dynamic.iterations, converged=dynamic.converged, stopped=dynamic.stopped, identifiability=[],
        wall_s=time.perf_counter() - t0, fvd_current=float(cond.rated_current), unfitted={}, not_determined=nd,
        dynamic=dynamic)


# --------------------------------------------------------------------------------------------------


def synthetic_curves(ehsv, fluid, cond: Conditions, n: int = 400, *, noise: float = 0.005,
                     hysteresis: float = 0.0, seed: int = 0, kinds=CURVES) -> dict:
    """Curves made by the model from known parameters: the current swept from -rated to +rated and
    back (``n`` points), each sweep offset by ``hysteresis / 2`` (A) against its direction, Gaussian
    noise of ``noise`` times each curve's range; flow versus drop at rated current from 10 % to 100 % of
    supply. ``ehsv.rated_current`` should be ``cond.rated_current``."""
    import jax.numpy as jnp

    from fcsjax.analysis import valve_static as vs

    rng = np.random.default_rng(seed)
    ir = cond.rated_current
    half = n // 2
    i = np.concatenate([np.linspace(-ir, ir, half), np.linspace(ir, -ir, n - half)])
    d = np.concatenate([np.ones(half), -np.ones(n - half)])
    i_eff = jnp.asarray(i - 0.5 * hysteresis * d)
    pr = cond.return_pressure
    out = {}
    for k in kinds:
        if k == FLOW_GAIN:
            x, y, xu, yu = i, np.asarray(vs.flow_gain_curve(ehsv, fluid, i_eff, cond.flow_gain_dp, pr)), "mA", "L/min"
        elif k == PRESSURE_GAIN:
            x, y, xu, yu = i, np.asarray(vs.pressure_gain_curve(ehsv, fluid, i_eff, cond.supply, pr)), "mA", "psi"
        elif k == LEAKAGE:
            x, y = i, np.asarray(vs.internal_leakage_curve(ehsv, fluid, i_eff, cond.supply, pr)) + cond.tare
            xu, yu = "mA", "L/min"
        else:
            x = np.linspace(0.1, 1.0, n) * cond.supply
            y = np.asarray(vs.flow_vs_pressure_drop_curve(ehsv, fluid, ir, jnp.asarray(x), pr))
            xu, yu = "psi", "L/min"
        y = y + noise * np.ptp(y) * rng.standard_normal(y.size)
        xs, ys = COLUMNS[k]
        out[k] = Curve(k, f"<synthetic {k}>", x, y, f"{xs.names[0]} [{xu}]", f"{ys.names[0]} [{yu}]", xu, yu)
    return out
