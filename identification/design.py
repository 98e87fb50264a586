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
   best point it evaluated kept). ``J`` comes from a forward-mode pass through the solver (one
   tangent per parameter) and the criterion's gradient in the input's variables from a second
   forward-mode pass over that one: the servovalve's square-root flow law and the check valves make the plant
   nonlinear at test amplitudes (a 1.5 mA multisine's record is 52 % rms off the small-signal one), and the
   criterion the fit will see is the nonlinear one.

The designed and the baseline test (the SPACE file's own scenario input) are then evaluated alike, by
the Jacobian :func:`identification.fit.residual_function` computes for ``fcsjax fit`` of that record:
predicted standard errors (known noise: ``s^2 = 1``), correlations, criterion, and each limit's
margin on the simulated record. A designed test that leaves a limit is scaled down until it does not.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree
from jax.scipy.linalg import expm

from fcsjax import scenario as _scenario
from fcsjax.files import records as _io, toml as _toml
from fcsjax.physics import params as _params, units
from fcsjax.physics.signals import Constant, Sequence, Sine, Sum
from fcsjax.physics.system import RigInputs
from fcsjax.solve.simulate import SolverConfig, equilibrium, prepared, scaled_field, simulate_arrays
from identification.fit import Experiment, FitParameter, covariance, residual_function, simulate_experiment

__all__ = ["CRITERIA", "CRITERION_DEFINITIONS", "INPUT_TYPES", "DesignError", "DesignResult", "Limits", "Space",
           "TestReport", "criterion", "design_json", "design_test", "evaluate", "linear_basis", "load_space",
           "scenario_toml",
           "small_signal_search", "step_basis", "step_grid", "tone_grid", "verification_json", "verify",
           "write_design_outputs"]

CRITERIA = ("D", "A", "E", "MV")
INPUT_TYPES = ("multisine", "steps", "both")
DEFAULT_STEPS = 16
MAX_STEPS = 200
SHARPNESS = 50.0  # of the smooth maximum the MV criterion is optimised with (within log(p) / 50 of the maximum)
MAX_TONES = 200
DEFAULT_TONES = 32
PEAK_POINTS = 16  # points per sample interval at which the current's peak is found
PENALTY = 1e3  # weight of a limit's squared relative excess in the objective
PRESSURE_CHANNELS = ("p_a_1", "p_b_1")


class DesignStopped(Exception):
    """Raised by :func:`design_test` once its ``stop`` is set, between stages (Ctrl-C)."""


class DesignError(ValueError):
    """A bad design-space file or design request (one line, naming the file and key)."""


# --------------------------------------------------------------------------------------------------
# The design space
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Limits:
    """The bench's limits, SI; None where the file sets none. ``stroke``: the largest ``|xp_1|``;
    ``pressure``: the range of both chamber pressures."""

    current: float
    stroke: float | None = None
    pressure_min: float | None = None
    pressure_max: float | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class Space:
    """A loaded design space: the bench (a :class:`fcsjax.scenario.Scenario`, whose input is the
    baseline test), the parameters to identify, the sensors, the input family and the limits."""

    source: str
    scenario: _scenario.Scenario
    paths: tuple  # parameter paths in the rig's tree
    nominal: np.ndarray  # SI
    units: tuple  # SI unit of each
    noise: dict  # sensed channel -> (sigma, relative to the baseline record's peak-to-peak)
    frequencies: np.ndarray  # Hz, the tones the design may use (none for a step sequence alone)
    start: float  # s, the designed input's onset
    limits: Limits
    step_times: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))  # s, the levels' onsets
    criterion: str = "D"
    starts: int = 8
    seed: int = 0
    refine_tones: int = 8
    refine_iterations: int = 8
    input_type: str = "multisine"  # the family: "multisine", "steps" or "both"
    relative_to: str = "nominal"  # the criterion's parameter scaling: "nominal" values or the "baseline" test's errors
    raw: dict = dataclasses.field(default_factory=dict)  # the scenario's tables as read (for scenario.toml)

    @property
    def channels(self) -> tuple:
        return tuple(sorted(self.noise))

    def params(self):
        return self.scenario.params

    def inputs(self, signal):
        """The rig's inputs with ``signal`` as the valve current (the baseline's other inputs kept)."""
        base = self.scenario.inputs
        return RigInputs(current=signal, force=base.force, failures=base.failures)


_DESIGN_KEYS = ("identify", "criterion", "relative_to", "starts", "seed", "input", "limits", "refine_tones",
                "refine_iterations")
RELATIVE_TO = ("nominal", "baseline")
_INPUT_KEYS = ("type", "f0", "f1", "tones", "spacing", "start", "steps")
_LIMIT_KEYS = ("current", "stroke", "pressure_min", "pressure_max")


def load_space(path: str | Path) -> Space:
    """A design space from a TOML file: a single-actuator scenario (its input is the baseline test,
    its ``[noise]`` the sensors) and a ``[design]`` table. DesignError, one line, if it is wrong."""
    path = Path(path)
    text = _toml.read_text(path, DesignError, "a design-space file")
    try:
        table = _toml.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise DesignError(f"{path}: malformed TOML: {' '.join(str(e).split())}") from None
    return space_from_table(table, str(path), path.parent)


def space_from_table(table: dict, source: str = "<design space>", base_dir=None) -> Space:
    r = _toml.Reader(source, DesignError)
    if not isinstance(table.get("design"), dict):
        raise r.error("design", "missing (a [design] table: identify, input, limits)" if "design" not in table
                      else f"expected a table, got {_toml.describe(table['design'])}")
    raw = {k: v for k, v in table.items() if k != "design"}
    sim = raw.get("simulation", {})
    if isinstance(sim, dict) and sim.get("rig", _scenario.ACTIVE_ACTIVE) != _scenario.SINGLE_ACTUATOR:
        rig = sim.get("rig", _scenario.ACTIVE_ACTIVE)
        raise r.error("simulation.rig", f"{rig!r}: design-test designs open-loop tests of the single-actuator "
                                        f"rig (rig = \"{_scenario.SINGLE_ACTUATOR}\")")
    try:
        sc = _scenario.from_table(raw, source, base_dir)
    except _scenario.ScenarioError as e:
        raise DesignError(str(e)) from None
    d = r.table("design", table["design"], _DESIGN_KEYS, ("identify", "limits"))

    # the parameters to identify, each with its nominal value (default: the scenario's)
    ident = d["identify"]
    if not isinstance(ident, dict) or not ident:
        raise r.error("design.identify", "expected a table of parameter paths and nominal values, e.g. "
                                         '"actuator.fluid.bulk_modulus" = "1.2 GPa"')
    params, paths, nominal, unit_list = sc.params, [], [], []
    for p, v in ident.items():
        key = f'design.identify."{p}"'
        try:
            meta = _params.field_meta(params, p)
        except _params.ParameterError as e:
            raise r.error(key, str(e)) from None
        unit = meta.get("unit", "1")
        value = float(_params.get(params, p)) if v == "nominal" else r.quantity(key, v, unit)
        try:
            _params.check_value(p, value, meta)
        except _params.ParameterError as e:
            raise r.error(key, str(e)) from None
        if not value > 0:
            raise r.error(key, f"{v!r}: a parameter to identify needs a positive nominal value (its errors are "
                               "relative to it)")
        params = _params.replace(params, p, value)
        paths.append(p)
        nominal.append(value)
        unit_list.append(unit)
    sc = dataclasses.replace(sc, params=params)

    # the sensors: the scenario's [noise] channels
    noise = dict(sc.noise.channels)
    if not noise:
        raise r.error("noise", "no sensors: name each sensed channel's noise in [noise], e.g. xp_1 = \"1 %\" "
                               "(of the baseline record's peak-to-peak) or p_a_1 = \"0.1 bar\"")
    for c, (s, _) in noise.items():
        if not s > 0:
            raise r.error(f"noise.{c}", "a sensor's noise must be positive (the information is infinite at zero)")

    # the input family
    inp = r.table("design.input", d.get("input", {}), _INPUT_KEYS)
    family = r.string("design.input.type", inp.get("type", "multisine"), INPUT_TYPES)
    if family == "multisine" and "steps" in inp:
        raise r.error("design.input.steps", 'a multisine has no steps (type = "steps" or "both" for a step sequence)')
    f0 = r.quantity("design.input.f0", inp.get("f0", "1 Hz"), "Hz")
    dt = float(sc.ts[1] - sc.ts[0])
    f1 = r.quantity("design.input.f1", inp["f1"], "Hz") if "f1" in inp else 0.4 / dt
    tones = r.positive_integer("design.input.tones", inp.get("tones", DEFAULT_TONES))
    if tones > MAX_TONES:
        raise r.error("design.input.tones", f"{tones}: at most {MAX_TONES}")
    if not 0 < f0 < f1:
        raise r.error("design.input", f"need 0 < f0 < f1, got f0 = {f0:g} Hz, f1 = {f1:g} Hz")
    if f1 > 0.5 / dt:
        raise r.error("design.input.f1", f"{f1:g} Hz is above the record's Nyquist frequency {0.5 / dt:g} Hz")
    spacing = r.string("design.input.spacing", inp.get("spacing", "log"), ("log", "linear"))
    start = r.quantity("design.input.start", inp.get("start", "0 s"), "s")
    if not sc.ts[0] <= start < sc.ts[-1]:
        raise r.error("design.input.start", f"{start:g} s is outside the record (0 to {sc.ts[-1]:g} s)")
    freqs = tone_grid(f0, f1, tones, spacing, float(sc.ts[-1]) - start) if family != "steps" else np.zeros(0)
    step_times = np.zeros(0)
    if family != "multisine":
        steps = r.positive_integer("design.input.steps", inp.get("steps", DEFAULT_STEPS))
        step_times = step_grid(start, float(sc.ts[-1]), steps, dt)
        if steps > MAX_STEPS or step_times.size < steps:
            raise r.error("design.input.steps", f"{steps}: at most {min(MAX_STEPS, step_times.size)} levels fit the "
                                                f"record after the start, one sample interval apart or more")
    if family != "steps" and freqs.size == 0:
        raise r.error("design.input", f"no whole number of periods in the {float(sc.ts[-1]) - start:g} s after the "
                                      f"start lies between f0 = {f0:g} Hz and f1 = {f1:g} Hz")

    # the limits
    lim = r.table("design.limits", d["limits"], _LIMIT_KEYS, ("current",))
    current = r.quantity("design.limits.current", lim["current"], "A", "mA")
    values = {}
    for k, unit, ex in (("stroke", "m", "mm"), ("pressure_min", "Pa", "bar"), ("pressure_max", "Pa", "bar")):
        if k in lim:
            values[k] = r.quantity(f"design.limits.{k}", lim[k], unit, ex)
    for k in ("current", "stroke"):
        v = current if k == "current" else values.get(k)
        if v is not None and not v > 0:
            raise r.error(f"design.limits.{k}", f"{lim[k]!r}: must be positive")
    if "pressure_min" in values and "pressure_max" in values and not values["pressure_min"] < values["pressure_max"]:
        raise r.error("design.limits", "pressure_min must be below pressure_max")
    supply = float(sc.params.actuator.supply.pressure)
    if values.get("pressure_min", -math.inf) >= supply:
        raise r.error("design.limits.pressure_min", f"{lim['pressure_min']!r} is not below the supply's "
                                                    f"{supply / 1e6:.4g} MPa: no chamber can stay above it")
    if values.get("pressure_max", math.inf) <= 0:
        raise r.error("design.limits.pressure_max", f"{lim['pressure_max']!r}: must be above zero (gauge)")
    limits = Limits(current=current, **values)

    criterion_name = r.string("design.criterion", d.get("criterion", "D"), CRITERIA)
    relative_to = r.string("design.relative_to", d.get("relative_to", "nominal"), RELATIVE_TO)
    starts = r.positive_integer("design.starts", d.get("starts", 8))
    seed = d.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise r.error("design.seed", f"expected a non-negative integer, got {_toml.describe(seed)}")
    refine_tones = r.positive_integer("design.refine_tones", d.get("refine_tones", 8))
    refine_iterations = d.get("refine_iterations", 8)
    if isinstance(refine_iterations, bool) or not isinstance(refine_iterations, int) or refine_iterations < 0:
        raise r.error("design.refine_iterations", f"expected a non-negative integer, got "
                                                  f"{_toml.describe(refine_iterations)}")
    return Space(source=source, scenario=sc, paths=tuple(paths), nominal=np.asarray(nominal), units=tuple(unit_list),
                 noise=noise, frequencies=freqs, start=start, limits=limits, step_times=step_times, input_type=family,
                 criterion=criterion_name, starts=starts,
                 seed=seed, refine_tones=min(refine_tones, freqs.size), refine_iterations=refine_iterations,
                 relative_to=relative_to, raw=raw)


def step_grid(start: float, end: float, steps: int, dt: float) -> np.ndarray:
    """``steps`` onsets spread evenly from ``start`` over the record to ``end``, each on a sample instant
    (so that a level holds over whole samples; duplicates dropped)."""
    times = start + (end - start) * np.arange(steps) / steps
    return np.unique(np.rint(times / dt)) * dt


def tone_grid(f0: float, f1: float, tones: int, spacing: str, length: float) -> np.ndarray:
    """``tones`` frequencies from ``f0`` to ``f1`` (``log`` or ``linear`` spacing), each moved to the
    nearest whole number of periods in ``length`` (so that the tones are orthogonal over the record;
    duplicates dropped)."""
    freqs = np.geomspace(f0, f1, tones) if spacing == "log" else np.linspace(f0, f1, tones)
    df = 1.0 / length
    lo, hi = math.ceil(f0 / df - 1e-9), math.floor(f1 / df + 1e-9)
    if lo > hi:  # no whole period in the band (np.clip would put every tone at hi, below f0)
        return np.zeros(0)
    k = np.unique(np.clip(np.rint(freqs / df), lo, hi))
    return k[k >= 1] * df


# --------------------------------------------------------------------------------------------------
# Criteria
# --------------------------------------------------------------------------------------------------


def criterion(info, name: str, smooth: bool = False):
    """The criterion ``name`` of a Fisher information on relative parameters, larger is better:
    D ``log det M``, A ``-trace M^-1``, E ``lambda_min(M)``, MV (minimax variance) minus the largest
    standard error ``-max_i sqrt((M^-1)_ii)``: with ``relative_to = "baseline"`` the worst ratio of a
    parameter's error to the baseline test's. ``smooth``: MV's maximum as a log-sum-exp of the log
    errors (an upper bound within ``log(p) / SHARPNESS``, relative), for the optimisers' gradients."""
    if name == "MV":
        log_se = 0.5 * jnp.log(jnp.diag(jnp.linalg.inv(info)))
        if smooth:
            return -jnp.exp(jax.nn.logsumexp(SHARPNESS * log_se) / SHARPNESS)
        return -jnp.exp(jnp.max(log_se))
    if name == "D":
        return jnp.linalg.slogdet(info)[1]
    if name == "A":
        return -jnp.trace(jnp.linalg.inv(info))
    if name == "E":
        return jnp.linalg.eigvalsh(info)[0]
    raise ValueError(f"unknown criterion {name!r} (one of {', '.join(CRITERIA)})")


CRITERION_DEFINITIONS = {"D": "log det M", "A": "-trace M^-1", "E": "smallest eigenvalue of M",
                         "MV": "-max_i sqrt((M^-1)_ii), the largest standard error, negated"}


# --------------------------------------------------------------------------------------------------
# Stage 1: the small-signal information of each tone
# --------------------------------------------------------------------------------------------------


def _linearised(system, params, make_inputs, paths, nominal, channels, t0):
    """``rel -> (A, B, C, D, y0)``: the rig's exact linearisation about its equilibrium at zero input
    (in the solver's scaled states), with the parameters ``paths`` at ``nominal * rel``."""

    def model(rel):
        p = params
        for path, v, x in zip(paths, nominal, rel):
            p = _params.replace(p, path, v * x)
        u0 = jnp.asarray(0.0)
        y_eq, _ = equilibrium(system, p, make_inputs(Constant(u0)), t0)
        sysp = prepared(system, p)
        scale = sysp.scales(p)
        z0, unravel = ravel_pytree(jax.tree.map(jnp.divide, y_eq, scale))
        field = scaled_field(sysp)

        def f(z, u):
            return ravel_pytree(field(t0, unravel(z), (p, make_inputs(Constant(u)), scale)))[0]

        def out(z, u):
            y = jax.tree.map(jnp.multiply, unravel(z), scale)
            o = sysp.outputs(t0, y, p, make_inputs(Constant(u)))
            return jnp.stack([o[c] for c in channels])

        return (jax.jacfwd(f, 0)(z0, u0), jax.jacfwd(f, 1)(z0, u0), jax.jacfwd(out, 0)(z0, u0),
                jax.jacfwd(out, 1)(z0, u0), out(z0, u0))

    return model


def _even_samples(ts) -> float:
    dt = float(ts[1] - ts[0])
    if not np.allclose(np.diff(np.asarray(ts)), dt, rtol=1e-9, atol=0):
        raise ValueError("the small-signal basis needs evenly spaced samples")
    return dt


def linear_basis(system, params, make_inputs, paths, nominal, channels, ts, start, frequencies):
    """Each tone's small-signal response on ``channels`` and its sensitivity to the parameters.

    Returns ``(Y, dY, y0, dy0)``: ``Y[k, 0]`` the deviation of the outputs from their equilibrium at
    ``ts`` for the input ``sin(w_k (t - start))`` from ``start`` on (SI per unit input), ``Y[k, 1]``
    for ``cos``, shape ``(K, 2, N, m)``; ``dY`` its derivative in the relative parameters
    (``theta_j d/dtheta_j``), ``(K, 2, N, m, p)``; ``y0`` the equilibrium outputs ``(m,)`` and ``dy0``
    their sensitivity ``(m, p)``. ``make_inputs(signal)`` builds the system's inputs from the input signal.
    """
    ts = jnp.asarray(ts, dtype=float)
    freqs = jnp.asarray(frequencies, dtype=float)
    on = np.asarray(ts) >= start
    n_first = int(np.argmax(on))
    tau = ts[n_first:] - start
    dt = _even_samples(ts)
    model = _linearised(system, params, make_inputs, paths, jnp.asarray(nominal, dtype=float), channels, ts[0])

    def responses(rel):
        a, b, c, d, y0 = model(rel)
        phi = expm(a * dt)
        first = expm(a * tau[0])
        n = a.shape[0]

        def tone(freq):
            w = 2 * jnp.pi * freq
            x = jnp.linalg.solve(1j * w * jnp.eye(n) - a, b.astype(complex))

            def step(v, _):
                return phi @ v, v

            _, decay = jax.lax.scan(step, first @ x, None, length=tau.shape[0])  # e^{A tau_n} X
            e = jnp.exp(1j * w * tau)
            y = (x[None, :] * e[:, None] - decay) @ c.T + d[None, :] * e[:, None]
            y = jnp.concatenate([jnp.zeros((n_first, y.shape[1]), complex), y])
            return jnp.stack([y.imag, y.real])  # sin, cos

        return jax.vmap(tone)(freqs), y0

    ones = jnp.ones(len(paths))
    (y, y0), (dy, dy0) = jax.jit(lambda x: (responses(x), jax.jacfwd(responses)(x)))(ones)
    return np.asarray(y), np.asarray(dy), np.asarray(y0), np.asarray(dy0)


def step_basis(system, params, make_inputs, paths, nominal, channels, ts, step_times):
    """Each unit step's small-signal response on ``channels`` and its sensitivity to the parameters.

    Returns ``(Y, dY)``: ``Y[i]`` the deviation of the outputs from their equilibrium at ``ts`` for
    the input ``H(t - step_times[i])`` (SI per unit input; each onset on a sample instant), shape
    ``(S, N, m)``, from ``C A^-1 (e^{A tau} - I) B + D``; ``dY`` its derivative in the relative
    parameters, ``(S, N, m, p)``. A step sequence's levels ``v`` then give ``sum_i v_i (Y[i] - Y[i+1])``
    (``Y[S] = 0``: the last level holds to the end)."""
    ts = jnp.asarray(ts, dtype=float)
    dt = _even_samples(ts)
    onset = np.rint((np.asarray(step_times, dtype=float) - float(ts[0])) / dt).astype(int)
    if np.any(np.abs(float(ts[0]) + onset * dt - np.asarray(step_times)) > 1e-9 * max(dt, 1.0)):
        raise ValueError("the small-signal step basis needs each step on a sample instant")
    model = _linearised(system, params, make_inputs, paths, jnp.asarray(nominal, dtype=float), channels, ts[0])
    n_samples = ts.shape[0]

    def responses(rel):
        a, b, c, d, _ = model(rel)
        phi = expm(a * dt)
        x_inf = -jnp.linalg.solve(a, b)  # the step's final state deviation: e^{A tau} X - X with X = A^-1 B

        def step(v, _):
            return phi @ v, v

        _, decay = jax.lax.scan(step, -x_inf, None, length=n_samples)  # e^{A n dt} A^-1 B
        unit = (decay + x_inf[None, :]) @ c.T + d[None, :]  # (N, m), the response n samples after the onset
        n = jnp.arange(n_samples)

        def shifted(k):
            return jnp.where((n >= k)[:, None], unit[jnp.clip(n - k, 0, n_samples - 1)], 0.0)

        return jax.vmap(shifted)(jnp.asarray(onset))

    ones = jnp.ones(len(paths))
    y, dy = jax.jit(lambda x: (responses(x), jax.jacfwd(responses)(x)))(ones)
    return np.asarray(y), np.asarray(dy)


def _peak_grid(space_ts, start):
    ts = np.asarray(space_ts)
    dt = float(ts[1] - ts[0])
    return jnp.arange(start, float(ts[-1]) + 0.5 * dt / PEAK_POINTS, dt / PEAK_POINTS)


def _wave(a, ph, freqs, t, start):
    return jnp.sum(a[:, None] * jnp.sin(2 * jnp.pi * freqs[:, None] * (t - start)[None, :] + ph[:, None]), axis=0)


def _soft_peak(x, sharpness=200.0):
    """A smooth upper bound of ``max |x|`` (within ``log(n) / sharpness`` of it, relative)."""
    m = jnp.max(jnp.abs(x))
    return m * (1.0 + jnp.log(jnp.sum(jnp.exp(sharpness * (jnp.abs(x) / m - 1.0)))) / sharpness)


def _limit_excess(y_lim, lim_names, limits: Limits):
    """The sum of squared relative excesses of the record's limit channels over the limits."""
    total = jnp.asarray(0.0)
    for i, c in enumerate(lim_names):
        y = y_lim[..., i]
        if c == "xp_1" and limits.stroke is not None:
            total += jax.nn.relu(_soft_peak(y) / limits.stroke - 1.0) ** 2
        if c in PRESSURE_CHANNELS:
            if limits.pressure_max is not None:
                total += jax.nn.relu(_smooth_max(y) / limits.pressure_max - 1.0) ** 2
            if limits.pressure_min is not None:
                total += jax.nn.relu(1.0 - _smooth_min(y) / limits.pressure_min) ** 2
    return total


def _smooth_max(x, sharpness=200.0):
    scale = jnp.max(jnp.abs(x))
    m = jnp.max(x)
    return m + scale * jnp.log(jnp.sum(jnp.exp(sharpness * (x - m) / scale))) / sharpness


def _smooth_min(x, sharpness=200.0):
    return -_smooth_max(-x, sharpness)


def _limit_channels(limits: Limits) -> tuple:
    out = []
    if limits.stroke is not None:
        out.append("xp_1")
    if limits.pressure_min is not None or limits.pressure_max is not None:
        out += list(PRESSURE_CHANNELS)
    return tuple(out)


def _levels_wave(levels, step_times, t):
    """A step sequence's value at ``t``: 0 before the first onset, then ``levels[i]`` from ``step_times[i]``."""
    if len(step_times) == 0:
        return jnp.zeros_like(t)
    return Sequence(jnp.asarray(step_times), levels)(t)


def _input_wave(a, ph, freqs, levels, step_times, t, start):
    """The designed current at ``t``: the tones plus the step sequence."""
    return _wave(a, ph, freqs, t, start) + _levels_wave(levels, step_times, t)


def _split(w, K: int):
    """A design vector's parts: ``K`` tone amplitudes' variables, ``K`` phases, then the levels."""
    return w[:K], w[K:2 * K], w[2 * K:]


def small_signal_search(space: Space, sigma: dict, weights=None, progress=None):
    """Stage 1: the best amplitudes and phases of every tone and the best level of every step on the
    small-signal information, from ``space.starts`` random starts; the relative parameters scaled by
    ``weights`` (default 1) in the criterion. Returns ``(amplitudes, phases, levels, value,
    values_per_start)``."""
    weights = jnp.ones(len(space.paths)) if weights is None else jnp.asarray(weights)
    channels = space.channels
    lim_names = _limit_channels(space.limits)
    names = tuple(dict.fromkeys(channels + lim_names))
    args = (space.scenario.system, space.params(), space.inputs, space.paths, space.nominal, names, space.scenario.ts)
    K, S = len(space.frequencies), len(space.step_times)
    fit_idx = [names.index(c) for c in channels]
    lim_idx = [names.index(c) for c in lim_names]
    s = np.asarray([sigma[c] for c in channels])
    n, p = len(space.scenario.ts), len(space.paths)
    if K:
        y, dy, y0, dy0 = linear_basis(*args, space.start, space.frequencies)
    else:  # no tones: only the equilibrium from the tones' basis
        y, dy, y0, dy0 = (np.zeros((0, 2, n, len(names))), np.zeros((0, 2, n, len(names), p)),
                          *linear_basis(*args, space.start, np.ones(1))[2:])
    if S:
        ys, dys_ = step_basis(*args, space.step_times)
        pulse = ys - np.concatenate([ys[1:], np.zeros_like(ys[:1])])  # a unit level held from t_i to t_{i+1}
        dpulse = dys_ - np.concatenate([dys_[1:], np.zeros_like(dys_[:1])])
    else:
        pulse, dpulse = np.zeros((0, n, len(names))), np.zeros((0, n, len(names), p))
    dys = jnp.asarray(dy[:, :, :, fit_idx, :] / s[None, None, None, :, None]) * weights  # (K, 2, N, m, p)
    dls = jnp.asarray(dpulse[:, :, fit_idx, :] / s[None, None, :, None]) * weights  # (S, N, m, p)
    j0 = jnp.asarray(dy0[fit_idx, :] / s[:, None]) * weights
    ylim, llim = jnp.asarray(y[:, :, :, lim_idx]), jnp.asarray(pulse[:, :, lim_idx])
    ylim0 = jnp.asarray(y0[lim_idx])
    freqs = jnp.asarray(space.frequencies)
    grid = _peak_grid(space.scenario.ts, space.start)
    current = space.limits.current
    step_times = space.step_times

    def amplitudes(w):
        wa, ph, lv = _split(w, K)
        a = jax.nn.softplus(wa)
        c = current / _soft_peak(_input_wave(a, ph, freqs, lv, step_times, grid, space.start))
        return c * a, ph, c * lv

    def objective(w):
        a, ph, lv = amplitudes(w)
        cs, cc = a * jnp.cos(ph), a * jnp.sin(ph)
        jac = (jnp.einsum("k,knmp->nmp", cs, dys[:, 0]) + jnp.einsum("k,knmp->nmp", cc, dys[:, 1])
               + jnp.einsum("i,inmp->nmp", lv, dls) + j0[None])
        jac = jac.reshape(-1, jac.shape[-1])
        value = criterion(jac.T @ jac, space.criterion, smooth=True)
        rec = (ylim0 + jnp.einsum("k,knm->nm", cs, ylim[:, 0]) + jnp.einsum("k,knm->nm", cc, ylim[:, 1])
               + jnp.einsum("i,inm->nm", lv, llim))
        return -(value - PENALTY * _limit_excess(rec, lim_names, space.limits)), value

    opt = optax.lbfgs()
    value_and_grad = jax.value_and_grad(lambda w: objective(w)[0])

    @jax.jit
    def run(w):
        def body(carry, _):
            w, state = carry
            v, g = value_and_grad(w)
            updates, state = opt.update(g, state, w, value=v, grad=g, value_fn=lambda x: objective(x)[0])
            return (optax.apply_updates(w, updates), state), v

        (w, _), _ = jax.lax.scan(body, (w, opt.init(w)), None, length=200)
        return w, objective(w)

    rng = np.random.default_rng(space.seed)
    best, values = None, []
    for i in range(space.starts):
        w0 = jnp.concatenate([jnp.asarray(rng.normal(size=K) - 1.0), jnp.asarray(rng.uniform(0, 2 * np.pi, K)),
                              jnp.asarray(rng.normal(size=S))])
        w, (obj, value) = run(w0)
        values.append(float(value))
        if progress is not None:
            progress(f"small-signal start {i + 1}/{space.starts}: criterion {float(value):.6g}")
        if np.isfinite(float(obj)) and (best is None or float(obj) < best[0]):
            best = (float(obj), w, float(value))
    if best is None:
        raise RuntimeError("every small-signal start failed (non-finite criterion)")
    a, ph, lv = amplitudes(best[1])
    return np.asarray(a), np.mod(np.asarray(ph), 2 * np.pi), np.asarray(lv), best[2], values


# --------------------------------------------------------------------------------------------------
# Stage 2 and the evaluation: through the stiff solver
# --------------------------------------------------------------------------------------------------


def _config(space: Space) -> SolverConfig:
    return dataclasses.replace(space.scenario.config, adjoint="forward")


def _design_signal(a, ph, freqs, levels, step_times, start):
    """The designed current as a signal: the tones, plus the step sequence where there is one."""
    terms = tuple(Sine(amplitude=a[i], frequency=freqs[i], start=start, phase=ph[i]) for i in range(len(freqs)))
    if len(step_times):
        terms += (Sequence(jnp.asarray(step_times), levels),)
    return Sum(terms)


def refine(space: Space, sigma: dict, a, ph, levels, weights=None, progress=None, stop=None, on_best=None):
    """Stage 2: the amplitudes and phases of the ``space.refine_tones`` strongest tones of ``(a, ph)``
    and every step's level optimised on the nonlinear record, the criterion's gradient by forward mode
    over the solver's forward-mode Jacobian; the current's peak held at the limit. Returns
    ``(a, ph, freqs, levels, history)`` of the kept tones; ``on_best(a, ph, freqs, levels, value)`` is
    called with each better point as it is found (:class:`DesignState`)."""
    a, levels = np.asarray(a), np.asarray(levels)
    keep = np.sort(np.argsort(-a)[: space.refine_tones])
    keep = keep[a[keep] > 1e-3 * max(np.max(a, initial=0.0), np.max(np.abs(levels), initial=0.0))]
    freqs = jnp.asarray(space.frequencies[keep])
    ph = np.asarray(ph)[keep]
    a = a[keep]
    if space.refine_iterations == 0:
        return a, ph, np.asarray(freqs), levels, []
    K = len(keep)
    channels, lim_names = space.channels, _limit_channels(space.limits)
    s = jnp.asarray([sigma[c] for c in channels])
    weights = jnp.ones(len(space.paths)) if weights is None else jnp.asarray(weights)
    params, ts, config = _params.as_arrays(space.params()), jnp.asarray(space.scenario.ts), _config(space)
    grid = _peak_grid(space.scenario.ts, space.start)
    nominal = jnp.asarray(space.nominal)
    current = space.limits.current
    system, step_times = space.scenario.system, space.step_times

    def design(x):  # log amplitudes, phases, levels in units of the current limit -> the signal's own
        la, phases, lv = _split(x, K)
        amps, lv = jnp.exp(la), current * lv
        c = current / _soft_peak(_input_wave(amps, phases, freqs, lv, step_times, grid, space.start))
        return c * amps, phases, c * lv

    def record(rel, x):
        p = params
        for path, v, r in zip(space.paths, nominal, rel):
            p = _params.replace(p, path, v * r)
        amps, phases, lv = design(x)
        signal = _design_signal(amps, phases, freqs, lv, step_times, space.start)
        tr = simulate_arrays(system, p, _params.as_arrays(space.inputs(signal)), ts, None, config)
        fitted = jnp.stack([tr.outputs[c] for c in channels], axis=1) / s
        lim = jnp.stack([tr.outputs[c] for c in lim_names], axis=1) if lim_names else jnp.zeros((ts.shape[0], 0))
        return fitted, (lim, tr.ok)

    def objective(x):
        jac, (lim, ok) = jax.jacfwd(record, has_aux=True)(jnp.ones(len(space.paths)), x)
        jac = jac.reshape(-1, jac.shape[-1]) * weights
        value = criterion(jac.T @ jac, space.criterion, smooth=True)
        obj = value - PENALTY * _limit_excess(lim, lim_names, space.limits)
        obj = jnp.where(ok, obj, -jnp.inf)
        return obj, (obj, value)

    grad_fn = jax.jit(jax.jacfwd(objective, has_aux=True))
    x0 = np.concatenate([np.log(a), ph, levels / current])
    history, best = [], {"obj": -np.inf, "x": x0}

    class _Stopped(Exception):
        pass

    def fun(x):  # scipy minimises: minus the penalised criterion, and its gradient
        if stop is not None and stop.is_set():
            raise _Stopped
        g, (obj, value) = grad_fn(jnp.asarray(x))
        obj, g = float(obj), np.asarray(g, dtype=float)
        history.append(float(value))
        if progress is not None:
            progress(f"refinement through the solver of {K} tones and {len(step_times)} levels, evaluation "
                     f"{len(history)}: criterion {float(value):.6g}"
                     + ("" if np.isfinite(obj) else " (the solver failed)"))
        if not (np.isfinite(obj) and np.all(np.isfinite(g))):
            return 1e30, np.zeros_like(x)  # the line search backs off
        if obj > best["obj"]:
            best.update(obj=obj, x=np.array(x))
            if on_best is not None:
                amps, phases, lv = design(jnp.asarray(x))
                on_best(np.asarray(amps), np.mod(np.asarray(phases), 2 * np.pi), np.asarray(freqs), np.asarray(lv),
                        float(value))
        return -obj, -g

    from scipy.optimize import minimize

    try:
        minimize(fun, x0, jac=True, method="L-BFGS-B",
                 options={"maxiter": space.refine_iterations, "maxfun": 2 * space.refine_iterations + 1})
    except _Stopped:
        pass
    amps, phases, lv = design(jnp.asarray(best["x"]))
    return np.asarray(amps), np.mod(np.asarray(phases), 2 * np.pi), np.asarray(freqs), np.asarray(lv), history


@dataclasses.dataclass
class TestReport:
    """One test evaluated through the solver, as ``fcsjax fit`` would see its record."""

    inputs: object
    outputs: dict  # name -> array, SI (the noise-free record)
    std_errors: np.ndarray  # SI
    relative_std_errors: np.ndarray
    correlation: np.ndarray
    information: np.ndarray  # (p, p) Fisher information on parameters relative to their nominal values
    criterion_value: float
    information_over_time: np.ndarray  # (N, p): relative std errors of a record ending at each sample
    limits: dict  # name -> {limit, value, margin}


def _information(space: Space, inputs, sigma: dict, outputs: dict):
    fps = [FitParameter(p, v, v / 10.0, v * 10.0) for p, v in zip(space.paths, space.nominal)]
    e = Experiment(space.scenario.system, space.params(), inputs, jnp.asarray(space.scenario.ts),
                   {c: np.asarray(outputs[c]) for c in space.channels}, {c: sigma[c] for c in space.channels},
                   name="design")
    residuals, everything = residual_function([e], fps, _config(space))
    u = jnp.asarray([fp.to_u(fp.initial) for fp in everything])
    r, ok, jac = residuals.with_jacobian(u)
    if not bool(ok):
        raise RuntimeError("the solver failed on the test's record")
    dxdu = np.asarray([float(jax.grad(fp.to_x)(u[j])) for j, fp in enumerate(everything)])
    return np.asarray(jac) / dxdu  # residuals per SI unit of each parameter


def evaluate(space: Space, inputs, sigma: dict, weights=None, outputs=None) -> TestReport:
    """A test (the rig's ``inputs``) through the solver: its record (``outputs`` where the caller has
    simulated it already), the predicted standard errors and correlations of the fit of that record,
    its criterion and its limits' margins."""
    if outputs is None:
        outputs = _record(space, inputs)
    jac_x = _information(space, inputs, sigma, outputs)
    x = space.nominal
    cov, se, corr = covariance(jac_x, x, 1.0)
    rel = jac_x * x  # (N m, p) on relative parameters
    w = np.ones(x.size) if weights is None else np.asarray(weights)
    value = float(criterion(jnp.asarray((rel * w).T @ (rel * w)), space.criterion))
    n, m = len(space.scenario.ts), len(space.channels)
    per_sample = rel.reshape(m, n, -1)  # the residuals run channel by channel
    cum = np.cumsum(np.einsum("mnp,mnq->npq", per_sample, per_sample), axis=0)
    over_time = np.full((n, x.size), np.inf)
    for k in range(n):
        w = np.linalg.eigvalsh(cum[k])
        if w[0] > 1e-12 * max(w[-1], 1e-300):
            over_time[k] = np.sqrt(np.diag(np.linalg.inv(cum[k])))
    return TestReport(inputs=inputs, outputs=outputs, std_errors=se, relative_std_errors=se / x, correlation=corr,
                      information=rel.T @ rel, criterion_value=value, information_over_time=over_time,
                      limits=limit_margins(space.limits, outputs))


def _record(space: Space, inputs) -> dict:
    """The noise-free record of a test (name -> array, SI); RuntimeError where the solver fails."""
    e = Experiment(space.scenario.system, space.params(), inputs, jnp.asarray(space.scenario.ts), {}, {})
    tr = simulate_experiment(e, space.params(), _config(space))
    if not bool(tr.ok):
        raise RuntimeError(f"the solver failed on the test's record: {tr.message}")
    return {k: np.asarray(v) for k, v in tr.outputs.items()}


def limit_margins(limits: Limits, outputs: dict) -> dict:
    """Each limit, the record's value against it and the margin (limit minus value, SI; negative: exceeded)."""
    out = {"current": {"limit": limits.current, "unit": "A", "value": float(np.max(np.abs(outputs["current_1"])))}}
    if limits.stroke is not None:
        out["stroke"] = {"limit": limits.stroke, "unit": "m", "value": float(np.max(np.abs(outputs["xp_1"])))}
    pmin = float(min(np.min(outputs[c]) for c in PRESSURE_CHANNELS))
    pmax = float(max(np.max(outputs[c]) for c in PRESSURE_CHANNELS))
    if limits.pressure_min is not None:
        out["pressure_min"] = {"limit": limits.pressure_min, "unit": "Pa", "value": pmin}
    if limits.pressure_max is not None:
        out["pressure_max"] = {"limit": limits.pressure_max, "unit": "Pa", "value": pmax}
    for k, v in out.items():
        v["margin"] = v["value"] - v["limit"] if k == "pressure_min" else v["limit"] - v["value"]
    return out


def _within(report_limits: dict, slack: float = 1e-9) -> bool:
    return all(v["margin"] >= -slack * abs(v["limit"]) for v in report_limits.values())


@dataclasses.dataclass
class DesignResult:
    space: Space
    sigma: dict  # sensed channel -> SI noise std (absolute)
    amplitudes: np.ndarray  # A
    phases: np.ndarray  # rad
    frequencies: np.ndarray  # Hz
    levels: np.ndarray  # A, the step sequence's level from each of ``space.step_times`` (none: a multisine)
    designed: TestReport
    baseline: TestReport
    small_signal_value: float
    small_signal_values: list
    refinement: list  # criterion per refinement iteration
    scaled_down: float  # the factor the limits' check applied to the amplitudes (1: none)
    wall_s: float

    @property
    def signal(self):
        return _design_signal(jnp.asarray(self.amplitudes), jnp.asarray(self.phases), jnp.asarray(self.frequencies),
                              jnp.asarray(self.levels), self.space.step_times, self.space.start)


def noise_sigmas(space: Space, baseline_outputs: dict) -> dict:
    """Each sensor's absolute noise (SI): a relative one taken of the baseline record's peak-to-peak,
    so that both tests are judged with the same sensors."""
    out = {}
    for c, (s, relative) in space.noise.items():
        out[c] = s * float(np.ptp(baseline_outputs[c])) if relative else s
        if not out[c] > 0:
            raise DesignError(f"{space.source}: noise.{c}: the baseline record's {c} is constant, so a relative noise "
                              "is zero; give it in the channel's unit")
    return out


STAGES = ("small-signal search", "refinement through the solver", "limits check through the solver")
"""The stages after which :class:`DesignState` holds a design (its ``best``), in order."""


@dataclasses.dataclass
class DesignState:
    """What :func:`design_test` has reached, filled in as it goes, for a run that is interrupted
    (:func:`write_interrupted_outputs`): the sensors' noise, the baseline test's report, and ``best``,
    the best design so far as ``(stage, amplitudes, phases, frequencies, levels, criterion value)``
    (replaced whole, so that another thread reads a consistent one; the peak current at the limit),
    the criterion the small-signal model's in the first stage, the solver's after."""

    sigma: dict | None = None
    baseline: TestReport | None = None
    best: tuple | None = None
    t0: float = dataclasses.field(default_factory=time.perf_counter)

    def reached(self, space: Space, stage: str, a, ph, freqs, levels, value: float) -> None:
        a, levels = _at_current_limit(space, a, ph, freqs, levels)
        self.best = (stage, np.asarray(a), np.asarray(ph), np.asarray(freqs), np.asarray(levels), float(value))


def _at_current_limit(space: Space, a, ph, freqs, levels):
    """The amplitudes and levels scaled down (never up) so that the sampled current's peak is the limit."""
    grid = _peak_grid(space.scenario.ts, space.start)
    peak = float(jnp.max(jnp.abs(_input_wave(jnp.asarray(a), jnp.asarray(ph), jnp.asarray(freqs), jnp.asarray(levels),
                                             space.step_times, grid, space.start))))
    to_limit = min(1.0, space.limits.current / peak) if peak > 0 else 1.0
    return np.asarray(a) * to_limit, np.asarray(levels) * to_limit


def design_test(space: Space, progress=None, stop=None, state: DesignState | None = None) -> DesignResult:
    """Design the test of ``space``: the small-signal search, the refinement through the solver, then
    the designed and the baseline test evaluated alike (:func:`evaluate`). ``state`` (a
    :class:`DesignState`) is kept up to date with the best design so far; once ``stop`` is set the
    refinement ends at its best point and no further stage starts (:class:`DesignStopped`)."""
    t0 = time.perf_counter()
    say = progress or (lambda msg: None)
    state = DesignState() if state is None else state

    def check():
        if stop is not None and stop.is_set():
            raise DesignStopped

    record = _record(space, space.scenario.inputs)
    sigma = noise_sigmas(space, record)
    state.sigma = sigma
    say("the baseline test through the solver")
    baseline = evaluate(space, space.scenario.inputs, sigma, outputs=record)
    weights = baseline.relative_std_errors if space.relative_to == "baseline" else np.ones(len(space.paths))
    if not np.all(np.isfinite(weights)):
        raise RuntimeError("the baseline test does not determine every parameter (infinite standard error): "
                           "relative_to = \"baseline\" needs one that does")
    wm = baseline.information * np.outer(weights, weights)
    baseline.criterion_value = float(criterion(jnp.asarray(wm), space.criterion))
    say(f"small-signal search over {len(space.frequencies)} tones and {len(space.step_times)} levels, "
        f"{space.starts} starts")
    state.baseline = baseline
    check()
    a, ph, lv, lin_value, lin_values = small_signal_search(space, sigma, weights, progress=say)
    state.reached(space, STAGES[0], a, ph, space.frequencies, lv, lin_value)
    check()
    if space.refine_iterations:
        say(f"the small-signal design: criterion {lin_value:.6g}; the refinement through the solver (its first "
            "evaluation compiles)")
    a, ph, freqs, lv, history = refine(space, sigma, a, ph, lv, weights, progress=say, stop=stop,
                                       on_best=lambda *best: state.reached(space, STAGES[1], *best))
    check()
    # the limits on the simulated record: the peak current exactly, then the rest by scaling down
    a, lv = _at_current_limit(space, a, ph, freqs, lv)
    if state.best is None or state.best[0] != STAGES[1]:  # no refinement (refine_iterations = 0)
        state.reached(space, STAGES[1], a, ph, freqs, lv, lin_value)
    state.best = (STAGES[2], *state.best[1:])
    factor, designed, why = 1.0, None, ""
    while factor >= 0.05:
        check()
        inputs = space.inputs(_design_signal(jnp.asarray(a * factor), jnp.asarray(ph), jnp.asarray(freqs),
                                             jnp.asarray(lv * factor), space.step_times, space.start))
        try:
            designed = evaluate(space, inputs, sigma, weights)
        except RuntimeError as e:  # the solver failed on the designed record: treated as leaving a limit
            designed, why = None, str(e)
        if designed is not None and _within(designed.limits):
            break
        factor *= 0.9
        state.best = (STAGES[2], a * factor, ph, np.asarray(freqs), lv * factor, state.best[5])
        say(f"the designed record {'leaves a limit' if designed is not None else 'fails to solve'}; amplitudes "
            f"scaled to {factor:.3g}")
    if designed is None or not _within(designed.limits):
        raise RuntimeError("no designed test within the limits (even at 5 % of its amplitude): check the limits "
                           f"against the rig's equilibrium{': ' + why if designed is None else ''}")
    return DesignResult(space=space, sigma=sigma, amplitudes=a * factor, phases=ph, frequencies=freqs,
                        levels=lv * factor, designed=designed,
                        baseline=baseline, small_signal_value=lin_value, small_signal_values=lin_values,
                        refinement=history, scaled_down=factor, wall_s=time.perf_counter() - t0)


# --------------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------------


def _report_json(space: Space, rep: TestReport) -> dict:
    return {
        "predicted_std_error": {p: {"value": float(se), "unit": u, "relative": float(rel)} for p, u, se, rel in
                                zip(space.paths, space.units, rep.std_errors, rep.relative_std_errors)},
        "criterion_value": rep.criterion_value,
        "correlation": [[float(c) for c in row] for row in rep.correlation],
        "limits": rep.limits,
    }


def design_json(res: DesignResult) -> dict:
    """``design.json``: the criterion, the parameters, the designed and the baseline test, the limits'
    margins on the designed record and the designed tones."""
    sp = res.space
    ratio = res.designed.std_errors / res.baseline.std_errors
    return {
        "status": "complete",
        "source": sp.source,
        "criterion": sp.criterion,
        "relative_to": sp.relative_to,
        "criterion_definition": CRITERION_DEFINITIONS[sp.criterion]
        + (" (M: the Fisher information on parameters relative to their nominal values)" if sp.relative_to == "nominal"
           else " (M: the Fisher information on parameters in units of the baseline test's standard errors)"),
        "parameters": {p: {"nominal": float(v), "unit": u} for p, v, u in zip(sp.paths, sp.nominal, sp.units)},
        "sensors": {c: {"sigma": float(res.sigma[c]), "unit": _io.CHANNELS[c].si_unit} for c in sp.channels},
        "designed": _report_json(sp, res.designed),
        "baseline": _report_json(sp, res.baseline),
        "std_error_ratio": {p: float(r) for p, r in zip(sp.paths, ratio)},
        "limits": res.designed.limits,
        "input_type": sp.input_type,
        "tones": [{"frequency_Hz": float(f), "amplitude_A": float(a), "phase_rad": float(p)}
                  for f, a, p in zip(res.frequencies, res.amplitudes, res.phases)],
        "steps": [{"time_s": float(t), "level_A": float(v)} for t, v in zip(sp.step_times, res.levels)],
        "start_s": sp.start,
        "small_signal": {"criterion_value": res.small_signal_value, "per_start": res.small_signal_values},
        "refinement": res.refinement,
        "scaled_down": res.scaled_down,
        "wall_s": res.wall_s,
    }


def scenario_toml(res: DesignResult) -> str:
    """The designed test as a scenario ``fcsjax simulate`` runs: the SPACE's bench, the designed
    current, the solver method the design evaluated it with, and the sensors' noise as absolute values."""
    sp = res.space
    head = [f"# Designed by fcsjax design-test from {sp.source}: {sp.criterion}-optimal for "
            + ", ".join(sp.paths) + ".",
            "# Predicted relative standard errors (designed / baseline): "
            + ", ".join(f"{p.rsplit('.', 1)[-1]} {100 * d:.3g} % / {100 * b:.3g} %" for p, d, b in
                        zip(sp.paths, res.designed.relative_std_errors, res.baseline.relative_std_errors))]
    return _scenario_text(sp, res.sigma, res.amplitudes, res.phases, res.frequencies, res.levels, head)


def _scenario_text(sp: Space, sigma: dict, amplitudes, phases, frequencies, levels, head: list[str]) -> str:
    raw = json.loads(json.dumps(sp.raw))  # a copy
    raw.setdefault("simulation", {})["description"] = f"test designed by fcsjax design-test ({sp.criterion}-optimal)"
    inputs = raw.setdefault("inputs", {})
    terms = [{"type": "sine", "amplitude": f"{float(a) * 1e3!r} mA", "frequency": f"{float(f)!r} Hz",
              "phase": f"{float(p)!r} rad", "start": f"{float(sp.start)!r} s"}
             for a, f, p in zip(amplitudes, frequencies, phases)]
    if len(sp.step_times):
        terms.append({"type": "sequence", "steps": [{"time": f"{float(t)!r} s", "value": f"{float(v) * 1e3!r} mA"}
                                                    for t, v in zip(sp.step_times, levels)]})
    inputs["current_1"] = {"type": "sum", "terms": terms}
    # the solver the design evaluated the record with ("auto" picks another one for a plain simulation)
    raw.setdefault("solver", {})["method"] = _config(sp).method
    noise = {"seed": sp.scenario.noise.seed}
    for c in sp.channels:
        noise[c] = f"{float(sigma[c])!r} {_io.CHANNELS[c].si_unit}"
    raw["noise"] = noise
    # parameters: the nominal values the design was made at
    params = raw.setdefault("parameters", {})
    for p, v, u in zip(sp.paths, sp.nominal, sp.units):
        node = params
        parts = p.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = f"{float(v)!r} {u}"
    return "\n".join(head) + "\n\n" + _toml.dumps(raw)


def interrupted_json(space: Space, state: DesignState) -> dict:
    """``design.json`` of a run interrupted after its first stage: the best design so far, the stage
    it came from and its criterion, the baseline's (where evaluated), and what was not done."""
    stage, a, ph, freqs, lv, value = state.best
    base = state.baseline
    return {
        "status": "interrupted",
        "stage": stage,
        "source": space.source,
        "criterion": space.criterion,
        "relative_to": space.relative_to,
        "parameters": {p: {"nominal": float(v), "unit": u} for p, v, u in zip(space.paths, space.nominal, space.units)},
        "best_so_far": {"criterion_value": value,
                        "from": "the small-signal model" if stage == STAGES[0] else "the refinement through the solver"},
        "baseline": None if base is None else _report_json(space, base),
        "not_done": "the design's record was neither checked against the limits through the solver nor its "
                    "standard errors predicted: run design-test again to finish",
        "input_type": space.input_type,
        "tones": [{"frequency_Hz": float(f), "amplitude_A": float(x), "phase_rad": float(p)}
                  for f, x, p in zip(freqs, a, ph)],
        "steps": [{"time_s": float(t), "level_A": float(v)} for t, v in zip(space.step_times, lv)],
        "start_s": space.start,
        "wall_s": time.perf_counter() - state.t0,
    }


def write_interrupted_outputs(out, space: Space, state: DesignState) -> list[str]:
    """An interrupted run's ``design.json`` (:func:`interrupted_json`) and ``scenario.toml`` (the best
    design so far, unchecked: its header says so), together into ``out``; no figures (the record was
    not simulated). Nothing (an empty list) before the first stage has ended."""
    from fcsjax.files.output import jsonable, output_folder

    if state.best is None or state.sigma is None:
        return []
    stage, a, ph, freqs, lv, value = state.best
    head = [f"# INTERRUPTED: the best design so far (after the {stage}) by fcsjax design-test from {space.source}: "
            f"{space.criterion}-optimal for " + ", ".join(space.paths) + ".",
            "# Not yet checked against the limits through the solver, nor its standard errors predicted: "
            "run design-test again to finish."]
    doc = interrupted_json(space, state)
    with output_folder(out) as tmp:
        (tmp / "design.json").write_text(json.dumps(jsonable(doc), indent=2) + "\n")
        (tmp / "scenario.toml").write_text(_scenario_text(space, state.sigma, a, ph, freqs, lv, head))
    return ["design.json", "scenario.toml"]


def plot_design(res: DesignResult, folder: Path) -> list[str]:
    from fcsjax.files.output import figure as _figure

    sp, ts = res.space, np.asarray(res.space.scenario.ts)
    names = []
    des, base = res.designed.outputs, res.baseline.outputs
    # the input and its spectrum
    fig = _figure(figsize=(8, 6))
    ax1, ax2 = fig.subplots(2, 1)
    ax1.plot(ts, 1e3 * base["current_1"], color="0.6", label="baseline")
    ax1.plot(ts, 1e3 * des["current_1"], label="designed")
    ax1.axhline(1e3 * sp.limits.current, color="r", ls=":", lw=1)
    ax1.axhline(-1e3 * sp.limits.current, color="r", ls=":", lw=1, label="current limit")
    ax1.set(xlabel="time [s]", ylabel="valve current [mA]")
    ax1.legend(loc="upper right", fontsize=8)
    for y, lab, col in ((base["current_1"], "baseline", "0.6"), (des["current_1"], "designed", None)):
        f = np.fft.rfftfreq(ts.size, ts[1] - ts[0])
        spec = 2 * np.abs(np.fft.rfft(y)) / ts.size
        ax2.semilogx(f[1:], 1e3 * spec[1:], label=lab, color=col)
    ax2.set(xlabel="frequency [Hz]", ylabel="amplitude [mA]")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "input.png", dpi=110)
    names.append("input.png")
    # the predicted record
    chans = list(dict.fromkeys(list(sp.channels) + ["xp_1", "p_a_1", "p_b_1"]))
    fig = _figure(figsize=(8, 2.2 * len(chans)))
    axes = fig.subplots(len(chans), 1, sharex=True)
    for ax, c in zip(np.atleast_1d(axes), chans):
        ch = _io.CHANNELS[c]
        scale = units.to_si(1.0, ch.unit, ch.si_unit)
        ax.plot(ts, base[c] / scale, color="0.6", label="baseline")
        ax.plot(ts, des[c] / scale, label="designed")
        ax.set(ylabel=f"{c} [{ch.unit}]")
    np.atleast_1d(axes)[0].legend(fontsize=8)
    np.atleast_1d(axes)[-1].set(xlabel="time [s]")
    fig.tight_layout()
    fig.savefig(folder / "record.png", dpi=110)
    names.append("record.png")
    # the information over time
    fig = _figure(figsize=(8, 4))
    ax = fig.subplots()
    for j, p in enumerate(sp.paths):
        line, = ax.semilogy(ts, 100 * res.designed.information_over_time[:, j], label=f"{p} designed")
        ax.semilogy(ts, 100 * res.baseline.information_over_time[:, j], ls="--", color=line.get_color(),
                    label=f"{p} baseline")
    ax.set(xlabel="record ends at [s]", ylabel="predicted std error [% of nominal]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(folder / "information.png", dpi=110)
    names.append("information.png")
    return names


def write_design_outputs(out, res: DesignResult, verification=None, verification_interrupted=False) -> list[str]:
    """``design.json`` (with ``verified`` where a :class:`Verification` is given; status
    ``verification_interrupted`` where Ctrl-C stopped it), ``scenario.toml`` and the figures, all
    together into ``out``."""
    from fcsjax.files.output import jsonable, output_folder

    doc = design_json(res)
    if verification is not None:
        doc["verified"] = verification_json(res, verification)
    if verification_interrupted:
        doc["status"] = "verification_interrupted"
    with output_folder(out) as tmp:
        (tmp / "design.json").write_text(json.dumps(jsonable(doc), indent=2) + "\n")
        (tmp / "scenario.toml").write_text(scenario_toml(res))
        figs = plot_design(res, tmp)
    return ["design.json", "scenario.toml", *figs]


# --------------------------------------------------------------------------------------------------
# Verification: fits of noisy records
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Verification:
    """The scatter of the estimates over ``seeds`` noisy records of each test, each fitted as
    ``fcsjax fit`` fits (:func:`identification.fit.fit`, Levenberg-Marquardt from ``start_factor``
    times the nominal values)."""

    seeds: int
    start_factor: float
    estimates: dict  # "designed" / "baseline" -> (seeds, p) array, SI
    converged: dict  # -> number of converged fits
    scatter: dict  # -> (p,) sample standard deviation, SI
    wall_s: float


def verify(res: DesignResult, seeds: int = 16, start_factor: float = 1.1, seed: int = 1000, progress=None,
           stop=None) -> Verification:
    """Fit ``seeds`` noisy records of the designed and of the baseline test (noise drawn with the
    sensors' sigmas, seeds ``seed``, ``seed + 1``, ...) and measure the scatter of the estimates."""
    from identification.fit import fit

    sp = res.space
    t0 = time.perf_counter()
    fps = [FitParameter(p, start_factor * v, v / 10.0, v * 10.0) for p, v in zip(sp.paths, sp.nominal)]
    estimates, converged, scatter = {}, {}, {}
    for name, rep in (("designed", res.designed), ("baseline", res.baseline)):
        rows, ok = [], 0
        for k in range(seeds):
            if stop is not None and stop.is_set():
                raise KeyboardInterrupt
            rng = np.random.default_rng(seed + k)
            data = {c: rep.outputs[c] + res.sigma[c] * rng.standard_normal(rep.outputs[c].shape) for c in sp.channels}
            e = Experiment(sp.scenario.system, sp.params(), rep.inputs, jnp.asarray(sp.scenario.ts), data,
                           {c: res.sigma[c] for c in sp.channels}, name=f"{name}_{k}")
            f = fit([e], fps, max_iterations=30, config=_config(sp), stop=stop)
            rows.append(np.asarray(f.estimates))
            ok += bool(f.converged)
            if progress is not None:
                progress(f"verification: {name} record {k + 1}/{seeds}: "
                         + ", ".join(f"{x / v - 1:+.3%}" for x, v in zip(f.estimates, sp.nominal))
                         + ("" if f.converged else f" (NOT converged: {f.stopped})"))
        estimates[name] = np.stack(rows)
        converged[name] = ok
        scatter[name] = np.std(estimates[name], axis=0, ddof=1)
    return Verification(seeds=seeds, start_factor=start_factor, estimates=estimates, converged=converged,
                        scatter=scatter, wall_s=time.perf_counter() - t0)


def verification_json(res: DesignResult, v: Verification) -> dict:
    """The ``verified`` entry of ``design.json``: per test and parameter the scatter of the estimates,
    the predicted standard error and their ratio."""
    sp = res.space
    out = {"seeds": v.seeds, "start_factor": v.start_factor, "wall_s": v.wall_s}
    for name, rep in (("designed", res.designed), ("baseline", res.baseline)):
        out[name] = {"converged": v.converged[name], "parameters": {
            p: {"scatter": float(s), "predicted_std_error": float(se), "ratio": float(s / se), "unit": u,
                "mean_error": float(np.mean(v.estimates[name][:, j]) - sp.nominal[j])}
            for j, (p, u, s, se) in enumerate(zip(sp.paths, sp.units, v.scatter[name], rep.std_errors))}}
    return out
