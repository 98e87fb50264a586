"""Stage 2 and the evaluation, through the stiff solver: the refinement of the best start, and a
test's record, predicted standard errors and limits' margins as ``fcsjax fit`` would see them."""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from fcsjax.files.cache import jit
from fcsjax.physics import params as _params
from fcsjax.physics.signals import Sequence, Sine, Sum
from fcsjax.solve.simulate import SolverConfig, simulate_sensitivities
from identification.design.criteria import criterion
from identification.design.space import PENALTY, PRESSURE_CHANNELS, Limits, Space
from identification.design.waves import input_wave, limit_channels, limit_excess, peak_grid, soft_peak, split_variables
from identification.fit import Experiment, FitParameter, covariance, residual_function, simulate_experiment

# --------------------------------------------------------------------------------------------------
# Stage 2 and the evaluation: through the stiff solver
# --------------------------------------------------------------------------------------------------


def solver_config(space: Space) -> SolverConfig:
    return dataclasses.replace(space.scenario.config, adjoint="forward")


def design_signal(a, ph, freqs, levels, step_times, start):
    """The designed current as a signal: the tones, plus the step sequence where there is one."""
    terms = tuple(Sine(amplitude=a[i], frequency=freqs[i], start=start, phase=ph[i]) for i in range(len(freqs)))
    if len(step_times):
        terms += (Sequence(jnp.asarray(step_times), levels),)
    return Sum(terms)


class Refinement(eqx.Module):
    """What the refinement's objective reads of a design space, as one argument: its arrays (the
    kept tones' frequencies, the steps' onsets, the peak grid, the sensors' noise, the nominal values
    and the criterion's weights) traced, the rest static; so that its program is traced once per
    structure (the numbers of tones, steps, samples and parameters, the criterion, the limits), not
    once per space, through fcsjax.files.cache's door for kept programs (that a second run finds it
    kept is not yet measured)."""

    system: object
    params: object  # the rig's parameters, as arrays
    inputs: object  # the baseline's inputs, as arrays: the current replaced by the design's
    ts: jax.Array
    config: SolverConfig
    freqs: jax.Array
    step_times: jax.Array
    grid: jax.Array  # the current's peak is taken on it
    sigma: jax.Array  # the fitted channels' noise
    weights: jax.Array
    nominal: jax.Array
    paths: tuple = eqx.field(static=True)
    channels: tuple = eqx.field(static=True)
    lim_names: tuple = eqx.field(static=True)
    limits: Limits = eqx.field(static=True)
    criterion: str = eqx.field(static=True)
    start: float = eqx.field(static=True)

    def design(self, x):
        """Log amplitudes, phases, levels in units of the current limit -> the signal's own, the current's
        peak at the limit."""
        K, current = self.freqs.shape[0], self.limits.current
        la, phases, lv = split_variables(x, K)
        amps, lv = jnp.exp(la), current * lv
        c = current / soft_peak(input_wave(amps, phases, self.freqs, lv, self.step_times, self.grid, self.start))
        return c * amps, phases, c * lv

    def inputs_of(self, x):
        amps, phases, lv = self.design(x)
        signal = design_signal(amps, phases, self.freqs, lv, self.step_times, self.start)
        return eqx.tree_at(lambda inputs: inputs.current, self.inputs, signal)


def relative_params(paths, params, nominal, rel):
    """``params`` with the parameters ``paths`` at ``nominal * rel``."""
    for path, v, r in zip(paths, nominal, rel):
        params = _params.replace(params, path, v * r)
    return params


def _objective(problem: Refinement, x):
    """The penalised criterion of design ``x`` (-inf where the solver fails) and the criterion alone, from
    one solve of the record and its sensitivities (fcsjax.solve.simulate.simulate_sensitivities)."""
    make = eqx.Partial(relative_params, problem.paths, problem.params, problem.nominal)
    tr, sens = simulate_sensitivities(problem.system, make, jnp.ones(len(problem.paths)), problem.inputs_of(x),
                                      problem.ts, problem.config)
    jac = jnp.stack([sens[c] for c in problem.channels], axis=1) / problem.sigma[None, :, None]
    jac = jac.reshape(-1, jac.shape[-1]) * problem.weights
    value = criterion(jac.T @ jac, problem.criterion, smooth=True)
    lim = (jnp.stack([tr.outputs[c] for c in problem.lim_names], axis=1) if problem.lim_names
           else jnp.zeros((problem.ts.shape[0], 0)))
    obj = value - PENALTY * limit_excess(lim, problem.lim_names, problem.limits)
    return jnp.where(tr.ok, obj, -jnp.inf), value


@eqx.filter_jit
def _design(problem: Refinement, x):
    return problem.design(x)


@functools.partial(jit, xla_options=False)
def refinement_gradient(problem: Refinement, x):
    """``(gradient, (objective, criterion))`` of :func:`_objective` in ``x``, by reverse mode: the
    discrete adjoint of the record-and-sensitivities solve, whose cost does not grow with the number of
    tones and levels as forward over forward mode's does. Measured (benchmarks/design_gradient.py,
    2026-12-25): 8.12 s a call against forward over forward's 9.20 s with the example's 34 variables
    on 0.3 s; with 8 variables forward over forward is the cheaper (docs/benchmarks.md)."""
    (obj, value), g = jax.value_and_grad(_objective, argnums=1, has_aux=True)(problem, x)
    return g, (obj, value)


def refinement_problem(space: Space, sigma: dict, freqs, weights=None) -> Refinement:
    """The :class:`Refinement` of ``space`` over the tones ``freqs`` and its steps."""
    weights = np.ones(len(space.paths)) if weights is None else np.asarray(weights, dtype=float)
    config = dataclasses.replace(solver_config(space), adjoint="checkpoint")
    return Refinement(system=space.scenario.system, params=_params.as_arrays(space.params()),
                      inputs=_params.as_arrays(space.scenario.inputs), ts=jnp.asarray(space.scenario.ts), config=config,
                      freqs=jnp.asarray(freqs, dtype=float), step_times=jnp.asarray(space.step_times, dtype=float),
                      grid=peak_grid(space.scenario.ts, space.start),
                      sigma=jnp.asarray([sigma[c] for c in space.channels]), weights=jnp.asarray(weights),
                      nominal=jnp.asarray(space.nominal, dtype=float), paths=tuple(space.paths),
                      channels=tuple(space.channels), lim_names=limit_channels(space.limits), limits=space.limits,
                      criterion=space.criterion, start=float(space.start))


def refine(space: Space, sigma: dict, a, ph, levels, weights=None, progress=None, stop=None, on_best=None):
    """Stage 2: the amplitudes and phases of the ``space.refine_tones`` strongest tones of ``(a, ph)``
    and every step's level optimised on the nonlinear record, the criterion's gradient by reverse mode
    through the solve of the record and its sensitivities (:func:`refinement_gradient`); the current's
    peak held at the limit. Returns ``(a, ph, freqs, levels, history)`` of the kept tones;
    ``on_best(a, ph, freqs, levels, value)`` is called with each better point as it is found
    (:class:`DesignState`)."""
    a, levels = np.asarray(a), np.asarray(levels)
    keep = np.sort(np.argsort(-a)[: space.refine_tones])
    keep = keep[a[keep] > 1e-3 * max(np.max(a, initial=0.0), np.max(np.abs(levels), initial=0.0))]
    freqs = jnp.asarray(space.frequencies[keep])
    ph = np.asarray(ph)[keep]
    a = a[keep]
    if space.refine_iterations == 0:
        return a, ph, np.asarray(freqs), levels, []
    K = len(keep)
    step_times = space.step_times
    current = space.limits.current
    problem = refinement_problem(space, sigma, freqs, weights)
    design = functools.partial(_design, problem)

    def grad_fn(x):
        return refinement_gradient(problem, x)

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
    residuals, everything = residual_function([e], fps, solver_config(space))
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
        outputs = noise_free_record(space, inputs)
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


def noise_free_record(space: Space, inputs) -> dict:
    """The noise-free record of a test (name -> array, SI); RuntimeError where the solver fails."""
    e = Experiment(space.scenario.system, space.params(), inputs, jnp.asarray(space.scenario.ts), {}, {})
    tr = simulate_experiment(e, space.params(), solver_config(space))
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


def within_limits(report_limits: dict, slack: float = 1e-9) -> bool:
    return all(v["margin"] >= -slack * abs(v["limit"]) for v in report_limits.values())
