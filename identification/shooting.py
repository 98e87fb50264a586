"""Multiple shooting: the fit of :mod:`identification.fit` with each record cut into segments.

Single shooting simulates a record from its equilibrium at the first sample to the last. Over a long
record of a lightly damped response, a parameter far off puts the simulated oscillation out of phase
with the measured one, and the cost has local minima, one per slipped cycle, where Levenberg-Marquardt
stalls. Multiple shooting cuts each record into ``S`` segments of about equal length (segment k covers
samples ``b_k .. b_{k+1}``, sharing its boundary sample with the next; a shorter segment repeats its
last sample, so that all are simulated by one vmapped solve). Segment 1 starts from the equilibrium,
as single shooting does; segments 2..S start from states of their own, fitted with the parameters, in
the solver's scaled coordinates ``z = y / scale`` (``scale``: the system's reference values at the
initial parameters, held fixed), so that they are O(1). They start from the single-shooting
simulation at the initial parameters. Continuity residuals ``(end of segment k - start of segment
k+1) / continuity_sigma``, one per scaled state, join the data residuals; the phase of a segment
then errs by what its own length accumulates, and the optimiser may leave the trajectory
discontinuous on its way to the minimum.

The unknowns are ``w = [u, z_2 .. z_S of the first record, ... of the next ...]``; the residuals are
the data residuals in single shooting's order (records, channels, samples), then each record's
continuity residuals. A segment's residuals depend on the parameters and on its own initial state
only, so each record's segments are one vmapped ``jacfwd`` with respect to ``(u, own state)``: ``p + n``
tangents per segment (n = 39 states on the single-actuator rig), where a dense ``jacfwd`` in ``w``
would carry ``p + (S - 1) n``. The block-sparse Jacobian is assembled dense for Levenberg-Marquardt
(:func:`identification.fit.levenberg_marquardt`): ``(n_data + (S-1) n) x (p + (S-1) n)`` numbers
(18 MB for one parameter and 3 channels of 2000 samples at S = 10; ``J^T J`` 0.8 GFlop per
evaluation) and a normal-equations solve of order ``(S-1) n``.

The penalised continuity leaves defects of the order of ``continuity_sigma`` where they follow the
noise, and so biases the estimate a little; the fit therefore ends with single shooting from the
multiple-shooting estimate, which is in single shooting's basin by then and converges in a few
iterations. The result is that finish's :class:`identification.fit.FitResult` (the physical
parameters only; ``stopped`` says how many shooting iterations led there and the largest continuity
defect they left). A shooting stage that fails or is interrupted reports its own point, its shooting
states eliminated from the Jacobian through the square continuity block (``J_d,u - J_d,z J_c,z^-1
J_c,u``: the sensitivity of the continuous trajectory), so that its standard errors are still those
of the physical parameters.
"""

from __future__ import annotations

import dataclasses
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from fcsjax.physics.params import as_arrays
from fcsjax.solve.closed_loop import ClosedLoop
from fcsjax.solve.simulate import SolverConfig, equilibrium, simulate_arrays
from identification import fit as _fit

CONTINUITY_SIGMA = 1e-2
"""Weight of a continuity residual, in scaled state units (a fraction of each state's reference value).
Loose enough that the segments come apart while the parameters are far off (the single-shooting
finish closes them): from 3x the bulk modulus on the tests' rig record, 1e-3 took 18 shooting
iterations, 1e-2 13, 1e-1 60 (it stopped at the limit, in the basin still); from 3x the stiffness of
the tests' oscillator (10 segments), 1e-3 stalled at 2.3x and 1e-2 took 7."""

FINISH_ITERATIONS = 5  # the single-shooting finish's iterations, at least (beyond max_iterations if need be)

MAX_SEGMENTS = 50
MIN_SEGMENT_SAMPLES = 10  # sample intervals per segment, at least


def boundaries(n_samples: int, segments: int) -> np.ndarray:
    """Sample indices ``b_0 = 0 < b_1 < ... < b_S = n - 1`` of ``segments`` segments of about equal length."""
    return np.rint(np.arange(segments + 1) * (n_samples - 1) / segments).astype(int)


def check_segments(experiments, segments) -> None:
    """Raise ValueError naming the experiment if ``segments`` cannot cut one of them (closed loop, or
    fewer than MIN_SEGMENT_SAMPLES sample intervals per segment)."""
    if isinstance(segments, bool) or not isinstance(segments, (int, np.integer)) or not 1 <= segments <= MAX_SEGMENTS:
        raise ValueError(f"shooting_segments must be an integer from 1 to {MAX_SEGMENTS}, got {segments!r}")
    if segments == 1:
        return
    for e in experiments:
        if isinstance(e.system, ClosedLoop):
            raise ValueError(f"experiment {e.name!r}: multiple shooting is for open-loop records; a closed-loop "
                             "record (with its controller's sampled state) is fitted by single shooting only")
        n = int(e.ts.shape[0])
        if n - 1 < MIN_SEGMENT_SAMPLES * segments:
            raise ValueError(f"experiment {e.name!r}: {n} samples make fewer than {MIN_SEGMENT_SAMPLES} sample "
                             f"intervals in each of {segments} shooting segments (at most "
                             f"{(n - 1) // MIN_SEGMENT_SAMPLES} segments)")


class _Shooting(eqx.Module):
    """The segments of a group's records (:class:`identification.fit.model._Group`), stacked
    (members, segments, samples of a segment + 1), the last sample of a shorter segment repeated."""

    group: object  # the _Group
    segments: int = eqx.field(static=True)
    ts: jax.Array  # (members, S, L + 1)
    data: jax.Array  # (members, S, channels, L + 1)
    zscale: jax.Array  # (members, n): the scale of the shooting states (the system's, at the initial values)
    select: jax.Array  # (members, own parameters, all parameters): picks each member's own u


def _segment_indices(n: int, segments: int):
    """``(index, take)``: the record's sample index at each (segment, place), shape (S, L + 1), and
    the (segment, place) each sample is read from (each sample once: a boundary from the later segment)."""
    b = boundaries(n, segments)
    length = int(np.max(np.diff(b)))
    index = np.minimum(b[:-1, None] + np.arange(length + 1)[None, :], b[1:, None])
    seg = np.minimum(np.searchsorted(b, np.arange(n), side="right") - 1, segments - 1)
    return index, (seg, np.arange(n) - b[seg])


def _segment_blocks_impl(u, zs, shootings: tuple, shared: tuple, config: SolverConfig):
    """Per group: data residuals (members, S, C, L+1), scaled end states (members, S, n), success
    (members, S), and their derivatives by u and by the segment's own initial state."""
    out = []
    for sh, z in zip(shootings, zs):
        g = sh.group
        cfg = config if g.config is None else dataclasses.replace(g.config, adjoint=config.adjoint)
        fitted = list(shared) + list(g.local)

        def segment(v, z_own, k, ts_k, data_k, params, inputs, sigma, zscale, select, t_first):
            ul = select @ v
            x = [fp.to_x(v[j]) for j, fp in enumerate(shared)] + [fp.to_x(ul[i]) for i, fp in enumerate(g.local)]
            p = _fit.with_values(params, fitted, x)
            # Segment 1's start. Nothing it depends on is batched over the segments (t_first is the
            # record's first instant), so vmap solves it once per record, not once per segment.
            y_eq, eq_ok = equilibrium(g.system, p, inputs, t_first)
            flat_eq, unravel = ravel_pytree(y_eq)
            y0 = unravel(jnp.where(k == 0, flat_eq, z_own * zscale))
            tr = simulate_arrays(g.system, p, inputs, ts_k, y0, cfg)
            r = jnp.stack([(tr.outputs[c] - data_k[i]) / sigma[c] for i, c in enumerate(g.channels)])
            end = ravel_pytree(jax.tree.map(lambda a: a[-1], tr.states))[0] / zscale
            ok = tr.ok & jnp.where(k == 0, eq_ok, True)
            return (r, end), (r, end, ok)

        jac = jax.jacfwd(segment, argnums=(0, 1), has_aux=True)

        def member(z_m, ts_m, data_m, params, inputs, sigma, zscale, select, ts_full):
            ks = jnp.arange(sh.segments)
            return jax.vmap(jac, in_axes=(None, 0, 0, 0, 0, None, None, None, None, None, None))(
                u, z_m, ks, ts_m, data_m, params, inputs, sigma, zscale, select, ts_full[0])

        ((r_u, r_z), (e_u, e_z)), (r, end, ok) = jax.vmap(member)(
            z, sh.ts, sh.data, g.params, g.inputs, g.sigma, sh.zscale, sh.select, g.ts)
        out.append(dict(r=r, end=end, ok=ok, r_u=r_u, r_z=r_z, e_u=e_u, e_z=e_z))
    return out


_segment_blocks = eqx.filter_jit(_segment_blocks_impl)


class _Layout:
    """Where each experiment's residuals and shooting states sit in the stacked vectors."""

    def __init__(self, experiments, groups, n_params, segments, n_states):
        self.n_params, self.segments = n_params, segments
        self.where = {}  # experiment index -> (group, member)
        for gi, g in enumerate(groups):
            for m, i in enumerate(g.members):
                self.where[i] = (gi, m)
        self.data_rows, self.z_cols, self.c_rows, self.take = [], [], [], []
        row = 0
        for e in experiments:
            n, c = int(e.ts.shape[0]), len(e.channels())
            self.data_rows.append(row)
            row += n * c
            self.take.append(_segment_indices(n, segments)[1])
        self.n_data = row
        col = n_params
        for i in range(len(experiments)):
            n = n_states[i]
            self.z_cols.append(col)
            col += (segments - 1) * n
            self.c_rows.append(row)
            row += (segments - 1) * n
        self.n_rows, self.n_cols = row, col
        self.n_states = n_states


def _assemble(blocks, w, layout: _Layout, experiments, sigma_c):
    """The stacked residuals, success and dense Jacobian at unknowns ``w`` from the segment blocks."""
    P, S = layout.n_params, layout.segments
    r_all = np.zeros(layout.n_rows)
    jac = np.zeros((layout.n_rows, layout.n_cols))
    ok = True
    for i, e in enumerate(experiments):
        gi, m = layout.where[i]
        b = {k: np.asarray(v[m]) for k, v in blocks[gi].items()}
        ok = ok and bool(np.all(b["ok"]))
        n, N, C = layout.n_states[i], int(e.ts.shape[0]), len(e.channels())
        seg, pos = layout.take[i]
        z0 = layout.z_cols[i]
        zcols = z0 + (seg[:, None] - 1) * n + np.arange(n)[None, :]  # (N, n), meaningless where seg == 0
        later = seg > 0
        for c in range(C):
            rows = layout.data_rows[i] + c * N + np.arange(N)
            r_all[rows] = b["r"][seg, c, pos]
            jac[rows, :P] = b["r_u"][seg, c, pos]
            jac[rows[later, None], zcols[later]] = b["r_z"][seg[later], c, pos[later]]
        z = w[z0:z0 + (S - 1) * n].reshape(S - 1, n)
        eye = np.eye(n) / sigma_c
        for k in range(1, S):  # start of segment k (0-based) against the end of segment k - 1
            rows = layout.c_rows[i] + (k - 1) * n + np.arange(n)
            r_all[rows] = (b["end"][k - 1] - z[k - 1]) / sigma_c
            jac[rows, :P] = b["e_u"][k - 1] / sigma_c
            if k > 1:
                jac[rows, z0 + (k - 2) * n:z0 + (k - 1) * n] = b["e_z"][k - 1] / sigma_c
            jac[rows, z0 + (k - 1) * n:z0 + k * n] = -eye
    return r_all, ok and bool(np.all(np.isfinite(r_all))), jac


def reduce(r, jac, layout: _Layout):
    """The data residuals and their Jacobian in u along the continuous trajectory (shooting states
    eliminated through the continuity rows: ``J_d,u - J_d,z J_c,z^-1 J_c,u``)."""
    P, nd = layout.n_params, layout.n_data
    jd, jc = jac[:nd], jac[nd:]
    if jc.shape[0] == 0:
        return r[:nd], jd
    dz_du = np.linalg.solve(jc[:, P:], jc[:, :P])  # the continuity block is square, unit-diagonal blocks
    return r[:nd], jd[:, :P] - jd[:, P:] @ dz_du


def continuity_defect(r, layout: _Layout, sigma_c) -> float:
    """Largest continuity defect (scaled state units) in stacked residuals ``r``."""
    c = np.asarray(r[layout.n_data:])
    return float(np.max(np.abs(c)) * sigma_c) if c.size else 0.0


class _Reduced(_fit.FitState):
    """The state Levenberg-Marquardt updates (all unknowns), passing the physical part (u, data
    residuals, reduced Jacobian) on to the caller's :class:`identification.fit.FitState`."""

    def __init__(self, outer: _fit.FitState, layout: _Layout):
        super().__init__(history=outer.history, t0=outer.t0)
        self.outer, self.layout = outer, layout

    def reached(self, u, r, ok, jac) -> None:
        super().reached(u, r, ok, jac)
        rd, jd = reduce(np.asarray(r), np.asarray(jac), self.layout)
        self.outer.reached(jnp.asarray(u)[:self.layout.n_params], rd, ok, jd)


def _initial_states(e: _fit.Experiment, params, config: SolverConfig, segments: int):
    """Scaled initial states of segments 2..S (S - 1, n), their scale (n,), and the single-shooting
    residuals at ``params`` (channels x samples): the states are that simulation's at the boundaries
    (where it failed, the equilibrium there)."""
    system = e.system
    zscale = np.asarray(ravel_pytree(system.scales(as_arrays(params)))[0], dtype=float)
    zscale = np.where(zscale != 0, np.abs(zscale), 1.0)
    tr = _fit.simulate_experiment(e, params, config)
    r0 = np.concatenate([(np.asarray(tr.outputs[c]) - np.asarray(e.data[c])) / float(e.sigma[c]) for c in e.channels()])
    b = boundaries(int(e.ts.shape[0]), segments)[1:-1]
    z = np.stack([np.asarray(ravel_pytree(jax.tree.map(lambda a, j=j: a[j], tr.states))[0]) for j in b]) / zscale
    for j, t in enumerate(np.asarray(e.ts)[b]):
        if not np.all(np.isfinite(z[j])):
            y, _ = equilibrium(system, as_arrays(params), as_arrays(e.inputs), float(t))
            z[j] = np.asarray(ravel_pytree(y)[0]) / zscale
    return z, zscale, r0


class _Problem:
    """The multiple-shooting least-squares problem: ``value_jac(w) -> (r, ok, jac)`` (numpy, dense),
    the starting unknowns ``w0``, the layout, and the single-shooting residuals at the initial values."""

    def __init__(self, experiments, shared, segments: int, config: SolverConfig, continuity_sigma: float):
        everything = list(shared) + [fp for e in experiments for fp in e.local]
        P = len(everything)
        u0 = np.asarray([fp.to_u(fp.initial) for fp in everything])
        z_init, zscales, n_states, r_initial = [], [], [], []
        for e in experiments:
            own = list(e.local)
            p0 = _fit.with_values(e.params, list(shared) + own, [fp.initial for fp in list(shared) + own])
            cfg = config if e.config is None else dataclasses.replace(e.config, adjoint=config.adjoint)
            z, zs, r0 = _initial_states(e, p0, cfg, segments)
            z_init.append(z)
            zscales.append(zs)
            n_states.append(zs.size)
            r_initial.append(r0)
        self.r_initial = np.concatenate(r_initial)
        self.w0 = np.concatenate([u0] + [z.reshape(-1) for z in z_init])

        # Compiled on the structure, as residual_function's: the bounds' middles, not the initial values.
        canonical = tuple(_fit.canonical(fp) for fp in shared)
        groups = _fit.experiment_groups([dataclasses.replace(e, local=tuple(_fit.canonical(fp) for fp in e.local), name="")
                               for e in experiments], len(shared))
        self.layout = layout = _Layout(experiments, groups, P, segments, n_states)
        shootings = []
        for g in groups:
            es = [experiments[i] for i in g.members]
            index = [_segment_indices(int(e.ts.shape[0]), segments)[0] for e in es]
            select = np.zeros((len(es), len(g.local), P))
            for m, idx in enumerate(g.local_index):
                for q, j in enumerate(idx):
                    select[m, q, j] = 1.0
            shootings.append(_Shooting(
                group=g, segments=segments,
                ts=jnp.asarray(np.stack([np.asarray(e.ts, float)[ix] for e, ix in zip(es, index)])),
                data=jnp.asarray(np.stack([np.stack([np.asarray(e.data[c], float)[ix] for c in e.channels()], axis=1)
                                           for e, ix in zip(es, index)])),
                zscale=jnp.asarray(np.stack([zscales[i] for i in g.members])),
                select=jnp.asarray(select)))
        shootings = tuple(shootings)

        def unpack(w):
            zs = []
            for sh in shootings:
                per = []
                for i in sh.group.members:
                    n, z0 = layout.n_states[i], layout.z_cols[i]
                    z = w[z0:z0 + (segments - 1) * n].reshape(segments - 1, n)
                    per.append(np.concatenate([np.zeros((1, n)), z]))  # segment 1's: the equilibrium, unused
                zs.append(jnp.asarray(np.stack(per)))
            return zs

        def value_jac(w):
            w = np.asarray(w, dtype=float)
            blocks = _segment_blocks(jnp.asarray(w[:P]), unpack(w), shootings, canonical, config)
            return _assemble(blocks, w, layout, experiments, continuity_sigma)

        self.value_jac = value_jac


def fit_multiple_shooting(experiments, shared, segments: int, *, max_iterations: int = 100, rtol: float = 1e-9,
                          gtol: float = 1e-8, config: SolverConfig = SolverConfig(), progress=None, stop=None,
                          state: _fit.FitState | None = None, continuity_sigma: float = CONTINUITY_SIGMA,
                          global_search: str = "auto", global_points: int | None = None, log=None
                          ) -> _fit.FitResult:
    """:func:`identification.fit.fit` by multiple shooting with ``segments`` segments per record
    (Levenberg-Marquardt), finished by single shooting from its estimate; one segment is
    :func:`identification.fit.fit` itself.

    The shooting stage has ``max_iterations``; the finish what is left of them, at least
    FINISH_ITERATIONS. The result is the finish's (estimates, standard errors, fitted outputs and
    residual statistics of single shooting at its minimum), with ``cost_initial`` and
    ``initial_outputs`` single shooting's at the initial values; ``history`` holds the shooting
    stage's costs (data and continuity), then the finish's. ``global_search``, ``global_points`` and
    ``log`` are :func:`identification.fit.fit`'s, applied to the finish.
    """
    experiments = list(experiments)
    check_segments(experiments, segments)
    if segments == 1:
        return _fit.fit(experiments, shared, method="lm", max_iterations=max_iterations, rtol=rtol, gtol=gtol,
                        config=config, progress=progress, stop=stop, state=state, global_search=global_search,
                        global_points=global_points, log=log)
    if not (math.isfinite(continuity_sigma) and continuity_sigma > 0):
        raise ValueError(f"continuity_sigma must be positive, got {continuity_sigma!r}")
    state = _fit.FitState() if state is None else state
    config = dataclasses.replace(config, adjoint="forward")
    for e in experiments:
        _fit.check_paths(e.params, list(shared) + list(e.local))
    everything = list(shared) + [fp for e in experiments for fp in e.local]
    P = len(everything)
    t_start = time.perf_counter()
    problem = _Problem(experiments, shared, segments, config, continuity_sigma)
    layout, r_initial = problem.layout, problem.r_initial
    if state.r_initial is None:
        state.r_initial = r_initial  # the initial outputs reported: single shooting's, not the segments'

    inner = _Reduced(state, layout)
    w, history, stopped, _ = _fit.levenberg_marquardt(problem.value_jac, jnp.asarray(problem.w0), max_iterations,
                                                      rtol, gtol, progress, state=inner, stop=stop)
    w, used = np.asarray(w), len(history)
    if inner.u is not None and np.array_equal(np.asarray(inner.u), w):
        r, ok, jac = inner.r, inner.ok, inner.jac
    elif stopped.kind == _fit.INTERRUPTED:
        raise KeyboardInterrupt  # stopped before the first evaluation: nothing to report
    else:
        r, ok, jac = problem.value_jac(w)
    u = w[:P]
    shooting = (f"multiple shooting ({segments} segments, {used} iterations, largest continuity defect "
                f"{continuity_defect(r, layout, continuity_sigma):.2g} of a state's scale)")

    if stopped.kind in (_fit.FAILED, _fit.INTERRUPTED):
        if stopped.kind == _fit.FAILED:
            why = _fit.diagnose(experiments, everything, [float(fp.to_x(u[j])) for j, fp in enumerate(everything)],
                                config)
            stopped = stopped.said((": " + "; ".join(why)) if why else
                                   " (in a segment; the whole records solve at these values)")
        rd, jd = reduce(np.asarray(r), np.asarray(jac), layout)
        with np.errstate(all="ignore"):
            res = _fit.statistics(experiments, shared, everything, (rd, ok, jd), jnp.asarray(u), history,
                                   stopped.said(f" in {shooting}"), t_start, state.r_initial)
        return dataclasses.replace(res, cost_initial=0.5 * float(r_initial @ r_initial))

    # The finish: single shooting from the shooting estimate. On the tests' ringing rig record a
    # shooting stage with continuity_sigma 1e-3 left defects of 6e-4 of a state's scale; a second
    # stage 1000 times tighter closed them to 1e-6 (the solver's accuracy) and still stopped 0.6
    # standard errors from single shooting's minimum, at a lower data cost than that minimum's:
    # defects at the solver's accuracy, in the states the outputs are most sensitive to, followed the
    # noise (10^6 times tighter, the steps stalled on defects of 8e-6). From the shooting estimate
    # single shooting converges in 3 or 4 iterations to its own minimum.
    residuals, _ = _fit.residual_function(experiments, shared, config)
    finish = residuals.with_jacobian
    shown = None if progress is None else (lambda it, c: progress(it + used, c))
    budget = max(max_iterations - used, FINISH_ITERATIONS)
    u, history, stopped, _ = _fit.levenberg_marquardt(finish, jnp.asarray(u), budget, rtol, gtol, shown, state=state,
                                                      stop=stop)
    u, stopped, searched = _fit.search_if_needed(
        residuals, u, stopped, everything, global_search, state=state, stop=stop, log=log,
        points=_fit.GLOBAL_POINTS if global_points is None else int(global_points), max_iterations=max_iterations,
        rtol=rtol, gtol=gtol, coarse_factor=_fit.COARSE_FACTOR)
    res = _fit.finish(experiments, shared, everything, finish, u, history,
                       stopped.said(f" (single shooting from {shooting})"), t_start, config=config, failed_u=u,
                       state=state, searched=searched)
    return dataclasses.replace(res, cost_initial=0.5 * float(r_initial @ r_initial))
