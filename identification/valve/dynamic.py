"""The valve's dynamic acceptance test (SAE ARP490's frequency response): reading the measured
amplitude ratio and phase, and fitting the pilot stage's dynamics to them through the model's own
linearised response (:mod:`fcsjax.analysis.valve_dynamic`).

Fitted: ``pilot_natural_frequency`` (w_hp, rad/s), the pilot damping ratio d_hp (the model's
parameter is ``pilot_flow_pressure``, Kcp = 2 d_hp Av^2 / (w_hp Mv), set from it) and
``pilot_flow_gain`` (Kqp, m^2/s at ``pilot_reference_dp``: with the feedback geometry it sets the
spool loop's corner, Kqp r / (Av (r + b)) rad/s at the reference drop). The first stage (the
armature's 500 Hz) and the geometry stay as the parameter tree has them; the measured amplitude is
relative to the static value, so the static gain is not seen (the static curves fit it).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from fcsjax.files import records
from fcsjax.physics import units
from identification.valve.curves import Conditions, ValveDataError, csv_lines, header_cell

MIN_FR_POINTS = 5
FR_TITLE = "frequency response (current to spool, normalised)"


@dataclasses.dataclass(frozen=True)
class _Column:
    names: tuple
    example: str


_FREQ = _Column(("frequency", "freq", "f"), "'frequency [Hz]' or 'frequency_Hz'")
_AMP = _Column(("amplitude", "amplitude_ratio", "gain", "magnitude"), "'amplitude [dB]' or 'amplitude_dB'")
_PHASE = _Column(("phase", "phase_angle"), "'phase [deg]' or 'phase_deg'")


@dataclasses.dataclass
class FrequencyResponse:
    """A measured frequency response: frequency (Hz), amplitude ratio (dB, relative to the static
    value) and phase (deg, 0 at low frequency, lagging negative), in the file's order (increasing)."""

    path: str
    frequency_hz: np.ndarray
    amplitude_db: np.ndarray
    phase_deg: np.ndarray
    columns: tuple

    @property
    def n(self) -> int:
        return int(self.frequency_hz.size)


def read_frequency_response(path) -> FrequencyResponse:
    """Read a frequency-response CSV (columns frequency, amplitude in dB, phase; see docs/files.md).
    Raises :class:`ValveDataError` (one line naming the file) for a missing column or unit, a unit of
    the wrong kind, a non-number or non-finite value, too few points, a frequency that is not positive
    or not strictly increasing."""
    path = str(path)
    lines = csv_lines(path)
    if not lines or not lines[0].strip():
        raise ValveDataError(f"{path}:1: empty file, expected a header such as 'frequency [Hz],amplitude [dB],"
                             "phase [deg]'")
    cells = [c.strip() for c in lines[0].split(",")]
    parsed = [header_cell(c) for c in cells]
    picked = []
    for col in (_FREQ, _AMP, _PHASE):
        k = next((j for j, (name, _) in enumerate(parsed) if name in col.names and j not in picked), None)
        if k is None:
            raise ValveDataError(f"{path}:1: no {col.names[0]} column for the frequency response (expected e.g. "
                                 f"{col.example}; the header has {', '.join(repr(c) for c in cells)})")
        if not parsed[k][1]:
            raise ValveDataError(f"{path}:1: column {cells[k]!r} has no unit (write e.g. {col.example})")
        picked.append(k)
    (fk, ak, pk) = picked
    factors = []
    for k, si in ((fk, "Hz"), (pk, "deg")):
        try:
            factors.append(units.conversion_factor(parsed[k][1], si))
        except units.UnitError as e:
            raise ValveDataError(f"{path}:1: column {cells[k]!r}: {e} (expected a unit of {si})") from None
    f_factor, p_factor = factors
    if parsed[ak][1].lower() != "db":
        raise ValveDataError(f"{path}:1: column {cells[ak]!r}: the amplitude ratio must be in dB relative to the "
                             f"static value, got [{parsed[ak][1]}]")
    rows = [row for _, row in records.data_rows(path, lines, cells, picked, ValveDataError)]
    if len(rows) < MIN_FR_POINTS:
        raise ValveDataError(f"{path}: {len(rows)} data points, a frequency response needs at least {MIN_FR_POINTS}")
    data = np.asarray(rows, dtype=float)
    f, amp, ph = data[:, 0] * f_factor, data[:, 1], data[:, 2] * p_factor
    if np.any(f <= 0.0):
        n = int(np.argmax(f <= 0.0))
        raise ValveDataError(f"{path}: data point {n + 1}: the frequency must be positive, got {rows[n][0]:g} "
                             f"{parsed[fk][1]}")
    if np.any(np.diff(f) <= 0.0):
        n = int(np.argmax(np.diff(f) <= 0.0)) + 1
        raise ValveDataError(f"{path}: data point {n + 1}: the frequencies must increase strictly, got "
                             f"{rows[n][0]:g} after {rows[n - 1][0]:g} {parsed[fk][1]}")
    return FrequencyResponse(path, f, amp, ph, (cells[fk], cells[ak], cells[pk]))


def write_frequency_response_csv(path, fr: FrequencyResponse) -> None:
    """Write ``fr`` as a CSV in the schema :func:`read_frequency_response` reads."""
    with open(path, "w", newline="\n") as f:
        f.write("frequency [Hz],amplitude [dB],phase [deg]\n")
        f.writelines(f"{a!r},{b!r},{c!r}\n" for a, b, c in
                     zip(fr.frequency_hz.tolist(), fr.amplitude_db.tolist(), fr.phase_deg.tolist()))


# --------------------------------------------------------------------------------------------------

NAMES = ("pilot_natural_frequency", "pilot_damping", "pilot_flow_gain")
UNITS = dict(pilot_natural_frequency="rad/s", pilot_damping="1", pilot_flow_gain="m^2/s")
# Bounds: w_hp from 5 Hz to 5 kHz, d_hp from 0.02 to 10, Kqp within a factor 100 of the tree's.
_W_BOUNDS = (2 * math.pi * 5.0, 2 * math.pi * 5e3)
_D_BOUNDS = (0.02, 10.0)
_K_FACTOR = 100.0


def ehsv_with_dynamics(e, w, d, kqp):
    """``e`` with w_hp, Kqp and the Kcp that gives the damping ratio ``d`` (traceable)."""
    import equinox as eqx

    kcp = 2.0 * d * e.spool_area**2 / (w * e.spool_mass)
    return eqx.tree_at(lambda t: (t.pilot_natural_frequency, t.pilot_flow_pressure, t.pilot_flow_gain), e,
                       (w, kcp, kqp))


def pilot_damping(e) -> float:
    """d_hp of the tree's ``e`` (:func:`fcsjax.physics.components.ehsv.damping_ratio_pilot`)."""
    from fcsjax.physics.components import ehsv

    return float(ehsv.damping_ratio_pilot(e))


def model_bode(e, fluid, freqs_hz, dp_pilot):
    """Amplitude (dB) and unwrapped phase (deg) of the model's normalised response (numpy)."""
    from fcsjax.analysis import valve_dynamic as vd

    a, p = vd.bode(e, fluid, np.asarray(freqs_hz, dtype=float), dp_pilot)
    return np.asarray(a), np.asarray(p)


def synthetic_frequency_response(ehsv, fluid, cond: Conditions, freqs_hz=None, *, noise_db: float = 0.05,
                                 noise_deg: float = 0.5, seed: int = 0) -> FrequencyResponse:
    """A frequency response made by the model (:mod:`fcsjax.analysis.valve_dynamic`) at the test's
    pilot drop (supply less return), with Gaussian noise of ``noise_db`` and ``noise_deg``; default
    frequencies 40 points from 2 to 600 Hz."""
    f = np.geomspace(2.0, 600.0, 40) if freqs_hz is None else np.asarray(freqs_hz, dtype=float)
    a, p = model_bode(ehsv, fluid, f, cond.supply - cond.return_pressure)
    rng = np.random.default_rng(seed)
    a = a + noise_db * rng.standard_normal(f.size)
    p = p + noise_deg * rng.standard_normal(f.size)
    return FrequencyResponse("<synthetic frequency response>", f, a, p,
                             ("frequency [Hz]", "amplitude [dB]", "phase [deg]"))


@dataclasses.dataclass
class DynamicFit:
    """Result of :func:`fit_frequency_response` (SI unless a name says otherwise)."""

    names: tuple
    estimates: np.ndarray
    initial: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    std_errors: np.ndarray
    correlation: np.ndarray
    ehsv: object  # the Ehsv with the fitted dynamics
    data: FrequencyResponse
    model_amplitude_db: np.ndarray  # at the data's frequencies
    model_phase_deg: np.ndarray  # at the data's frequencies, on the measured phase's branch
    grid: tuple  # (Hz, dB, deg) on a dense grid over the data
    rms_db: float
    rms_deg: float
    figures: dict  # the fitted model's: peak dB and Hz, -3 dB and -90 deg frequencies, w_hp in Hz, Kcp, spool loop
    figure_std_errors: dict
    measured_figures: dict  # read off the data (linear interpolation)
    cost_initial: float
    cost_final: float
    iterations: int
    converged: bool
    stopped: str
    identifiability: list
    dp_pilot: float
    wall_s: float

    def parameters(self) -> dict:
        return {n: dict(estimate=float(x), unit=UNITS[n], std_error=float(s), initial=float(i), lower=float(lo),
                        upper=float(hi))
                for n, x, s, i, lo, hi in zip(self.names, self.estimates, self.std_errors, self.initial, self.lower,
                                              self.upper)}


def _jitted():
    global _JIT
    if _JIT is None:
        import jax
        import jax.numpy as jnp

        from fcsjax.analysis import valve_dynamic as vd

        def residuals(x, e, fluid, dp, f, amp, ph, sig_a, sig_p):
            ee = ehsv_with_dynamics(e, x[0], x[1], x[2])
            re, im = vd.normalised_response(ee, fluid, f, dp)
            c, s = jnp.cos(jnp.radians(ph)), jnp.sin(jnp.radians(ph))
            # the model's phase against the measured one, on any branch of the measured phase
            dphi = jnp.degrees(jnp.arctan2(im * c - re * s, re * c + im * s))
            return jnp.concatenate([(10.0 * jnp.log10(re**2 + im**2) - amp) / sig_a, dphi / sig_p])

        def value_jac(u, fps, e, fluid, dp, f, amp, ph, sig_a, sig_p):
            def g(v):
                r = residuals(_to_x(fps, v), e, fluid, dp, f, amp, ph, sig_a, sig_p)
                return r, r

            jac, r = jax.jacfwd(g, has_aux=True)(u)
            return r, jnp.all(jnp.isfinite(r)) & jnp.all(jnp.isfinite(jac)), jac

        def grid_cost(ws, ds, k, e, fluid, dp, f, amp, ph, sig_a, sig_p):
            one = lambda w, d: jnp.sum(residuals(jnp.stack([w, d, k]), e, fluid, dp, f, amp, ph, sig_a, sig_p) ** 2)  # noqa: E731
            return jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, None))(ws, ds)

        def figures_x(x, e, fluid, dp, fgrid):
            ee = ehsv_with_dynamics(e, x[0], x[1], x[2])
            return vd.bode(ee, fluid, fgrid, dp)

        _JIT = dict(value_jac=jax.jit(value_jac, static_argnames="fps"), grid_cost=jax.jit(grid_cost),
                    residuals=jax.jit(residuals), bode=jax.jit(figures_x),
                    bode_jac=jax.jit(jax.jacfwd(figures_x)))
    return _JIT


_JIT = None


def _to_x(fps, u):
    import jax.numpy as jnp

    return jnp.stack([fp.to_x(u[k]) for k, fp in enumerate(fps)])


def fit_frequency_response(fr: FrequencyResponse, cond: Conditions, *, ehsv=None, fluid=None,
                           max_iterations: int = 100, rtol: float = 1e-10, passes: int = 2,
                           progress=None) -> DynamicFit:
    """Fit w_hp, d_hp and Kqp of ``ehsv`` (default: the tree's) to the measured response ``fr`` at the
    pilot drop ``cond.supply - cond.return_pressure``: residuals amplitude (dB) and phase (deg, the
    angle between model and measurement, so any branch of the measured phase reads alike), each over
    its sigma; a grid over (w_hp, d_hp, Kqp) for the start, then Levenberg-Marquardt on the exact
    Jacobian in bounded coordinates, twice (sigmas 0.5 dB and 5 deg, then each group's rms residual),
    and the Gauss-Newton standard errors."""
    import jax
    import jax.numpy as jnp

    from fcsjax.analysis import valve_dynamic as vd
    from fcsjax.physics.params import Ehsv, Fluid
    from identification.fit import STATIONARY, FitParameter, covariance, identifiability_report, levenberg_marquardt

    t0 = time.perf_counter()
    e = jax.tree.map(float, Ehsv() if ehsv is None else ehsv)
    fluid = jax.tree.map(float, Fluid() if fluid is None else fluid)
    dp = float(cond.supply - cond.return_pressure)
    f, amp, ph = (jnp.asarray(v) for v in (fr.frequency_hz, fr.amplitude_db, fr.phase_deg))
    k0 = float(e.pilot_flow_gain)
    fns = _jitted()

    sig = [0.5, 5.0]
    ws = jnp.asarray(np.geomspace(_W_BOUNDS[0] * 1.5, _W_BOUNDS[1] / 1.5, 32))
    ds = jnp.asarray(np.geomspace(_D_BOUNDS[0] * 2, _D_BOUNDS[1] / 3, 16))
    best = (np.inf, None)
    for k in k0 * np.geomspace(1 / 30, 30, 15):
        cost = np.asarray(fns["grid_cost"](ws, ds, k, e, fluid, dp, f, amp, ph, *sig))
        cost = np.where(np.isfinite(cost), cost, np.inf)
        i, j = np.unravel_index(int(np.argmin(cost)), cost.shape)
        if cost[i, j] < best[0]:
            best = (float(cost[i, j]), (float(ws[i]), float(ds[j]), float(k)))
    start = best[1] if best[1] is not None else (float(e.pilot_natural_frequency), pilot_damping(e), k0)
    fps = (FitParameter("pilot_natural_frequency", start[0], *_W_BOUNDS),
           FitParameter("pilot_damping", start[1], *_D_BOUNDS),
           FitParameter("pilot_flow_gain", start[2], k0 / _K_FACTOR, k0 * _K_FACTOR))
    u = jnp.asarray([fp.to_u(fp.initial) for fp in fps])
    cost_initial, iterations, stopped = None, 0, None
    for _ in range(max(1, passes)):
        s_a, s_p = sig
        u, hist, stopped, _ = levenberg_marquardt(
            lambda v: fns["value_jac"](v, fps, e, fluid, dp, f, amp, ph, s_a, s_p), u, max_iterations, rtol, 1e-10,
            progress)
        if cost_initial is None:
            cost_initial = hist[0] if hist else float("nan")
        iterations += len(hist)
        r = np.asarray(fns["residuals"](_to_x(fps, u), e, fluid, dp, f, amp, ph, 1.0, 1.0))
        n = fr.n
        sig = [max(float(np.sqrt(np.mean(r[:n] ** 2))), 1e-6), max(float(np.sqrt(np.mean(r[n:] ** 2))), 1e-5)]
    r, _, jac = (np.asarray(v) for v in fns["value_jac"](u, fps, e, fluid, dp, f, amp, ph, *sig))
    x = np.asarray(_to_x(fps, u))
    dxdu = np.asarray([float(jax.grad(fp.to_x)(u[j])) for j, fp in enumerate(fps)])
    jac_x = jac / np.where(np.abs(dxdu) > 0, dxdu, 1e-300)
    s2 = float(r @ r) / max(r.size - x.size, 1)
    cov, se, corr = covariance(jac_x, x, s2)
    e_fit = jax.tree.map(float, ehsv_with_dynamics(e, *x))

    raw = np.asarray(fns["residuals"](jnp.asarray(x), e, fluid, dp, f, amp, ph, 1.0, 1.0))
    n = fr.n
    model_amp = fr.amplitude_db + raw[:n]
    model_ph = fr.phase_deg + raw[n:]
    fgrid = np.geomspace(min(0.5, float(fr.frequency_hz[0]) / 4), 2.0 * float(fr.frequency_hz[-1]), 801)
    ga, gp = (np.asarray(v) for v in fns["bode"](jnp.asarray(x), e, fluid, dp, jnp.asarray(fgrid)))
    figs = vd.response_figures(fgrid, ga, gp)
    rb = float(e.flapper_length + e.feedback_length)
    figs.update(pilot_natural_frequency_hz=float(x[0] / (2 * math.pi)), pilot_flow_pressure=float(e_fit.pilot_flow_pressure),
                spool_loop_rad_s=float(x[2] * e.flapper_length / (e.spool_area * rb)))
    fig_se = {k: None for k in figs}
    if np.all(np.isfinite(cov)):
        fig_se["pilot_natural_frequency_hz"] = float(se[0] / (2 * math.pi))
        fig_se["spool_loop_rad_s"] = float(se[2] * e.flapper_length / (e.spool_area * rb))
        g = float(e_fit.pilot_flow_pressure) * np.asarray([-1.0 / x[0], 1.0 / x[1], 0.0])  # Kcp = 2 d Av^2 / (w Mv)
        fig_se["pilot_flow_pressure"] = float(np.sqrt(max(g @ cov @ g, 0.0)))
        ja, jp = (np.asarray(v) for v in fns["bode_jac"](jnp.asarray(x), e, fluid, dp, jnp.asarray(fgrid)))
        kp = int(np.argmax(ga))
        if figs["peak_hz"] is not None:
            fig_se["peak_db"] = float(np.sqrt(max(ja[kp] @ cov @ ja[kp], 0.0)))
        for key, y, jy in (("bandwidth_3db_hz", ga, ja), ("phase_90_hz", gp, jp)):
            if figs[key] is not None:  # df = -(dy/dx dx) / (dy/df)
                j = int(np.argmin(np.abs(fgrid - figs[key])))
                slope = (y[min(j + 1, y.size - 1)] - y[max(j - 1, 0)]) / (fgrid[min(j + 1, y.size - 1)] - fgrid[max(j - 1, 0)])
                if slope != 0:
                    gx = -jy[j] / slope
                    fig_se[key] = float(np.sqrt(max(gx @ cov @ gx, 0.0)))
    measured = vd.response_figures(fr.frequency_hz, fr.amplitude_db, np.degrees(np.unwrap(np.radians(fr.phase_deg))))
    return DynamicFit(
        names=NAMES, estimates=x, initial=np.asarray([fp.initial for fp in fps]),
        lower=np.asarray([fp.lower for fp in fps]), upper=np.asarray([fp.upper for fp in fps]), std_errors=se,
        correlation=corr, ehsv=e_fit, data=fr, model_amplitude_db=model_amp, model_phase_deg=model_ph,
        grid=(fgrid, ga, gp), rms_db=float(np.sqrt(np.mean(raw[:n] ** 2))), rms_deg=float(np.sqrt(np.mean(raw[n:] ** 2))),
        figures=figs, figure_std_errors=fig_se, measured_figures=measured, cost_initial=float(cost_initial),
        cost_final=0.5 * float(r @ r), iterations=iterations, converged=stopped.kind == STATIONARY,
        stopped=stopped.message, identifiability=identifiability_report(list(NAMES), x, se, corr), dp_pilot=dp,
        wall_s=time.perf_counter() - t0)
