"""Stage 1: the small-signal search on the exact linearisation of the rig about its equilibrium."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree
from jax.scipy.linalg import expm

from fcsjax.physics import params as _params
from fcsjax.physics.signals import Constant
from fcsjax.solve.simulate import equilibrium, prepared, scaled_field
from identification.design.criteria import criterion
from identification.design.space import PENALTY, Space
from identification.design.waves import WaveBasis, limit_channels, limit_excess, peak_grid, soft_peak, split_variables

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


def small_signal_search(space: Space, sigma: dict, weights=None, progress=None):
    """Stage 1: the best amplitudes and phases of every tone and the best level of every step on the
    small-signal information, from ``space.starts`` random starts; the relative parameters scaled by
    ``weights`` (default 1) in the criterion. Returns ``(amplitudes, phases, levels, value,
    values_per_start)``."""
    weights = jnp.ones(len(space.paths)) if weights is None else jnp.asarray(weights)
    channels = space.channels
    lim_names = limit_channels(space.limits)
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
    wave = WaveBasis(space.frequencies, space.step_times, peak_grid(space.scenario.ts, space.start), space.start)
    current = space.limits.current

    def amplitudes(w):
        wa, ph, lv = split_variables(w, K)
        a = jax.nn.softplus(wa)
        c = current / soft_peak(wave(a, ph, lv))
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
        return -(value - PENALTY * limit_excess(rec, lim_names, space.limits)), value

    opt = optax.lbfgs()
    value_and_grad = jax.value_and_grad(lambda w: objective(w)[0])

    # Every start's descent in one program: the L-BFGS scan vmapped over the starts.
    @jax.jit
    @jax.vmap
    def run(w):
        def body(carry, _):
            w, state = carry
            v, g = value_and_grad(w)
            updates, state = opt.update(g, state, w, value=v, grad=g, value_fn=lambda x: objective(x)[0])
            return (optax.apply_updates(w, updates), state), v

        (w, _), _ = jax.lax.scan(body, (w, opt.init(w)), None, length=200)
        return w, objective(w)

    rng = np.random.default_rng(space.seed)
    w0 = []
    for _ in range(space.starts):  # drawn start by start, as before the starts were one program
        w0.append(np.concatenate([rng.normal(size=K) - 1.0, rng.uniform(0, 2 * np.pi, K), rng.normal(size=S)]))
    ws, (objs, vals) = run(jnp.asarray(np.array(w0)))
    best, values = None, []
    for i in range(space.starts):
        obj, value = float(objs[i]), float(vals[i])
        values.append(value)
        if progress is not None:
            progress(f"small-signal start {i + 1}/{space.starts}: criterion {value:.6g}")
        if np.isfinite(obj) and (best is None or obj < best[0]):
            best = (obj, ws[i], value)
    if best is None:
        raise RuntimeError("every small-signal start failed (non-finite criterion)")
    a, ph, lv = amplitudes(best[1])
    return np.asarray(a), np.mod(np.asarray(ph), 2 * np.pi), np.asarray(lv), best[2], values
