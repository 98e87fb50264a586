"""Peer benchmark: fcsjax's solver against SUNDIALS CVODES (through CasADi) on the single-actuator rig.

    python benchmarks/peers.py --json PATH [--quick] [--solver NAME] [--jacobian-reuse N]

The case: :class:`fcsjax.Rig` with ``RigParams()`` defaults except a 3000 psi supply and a 2e6 N/m load
spring, a 4 mA valve-current step at 0.1 s (``RigInputs(current=Step(0.1, 0.004))``), saved at 1 kHz over
0..1 s, from the powered equilibrium at t = 0. Derivatives are taken with respect to three parameters,
``actuator.fluid.bulk_modulus``, ``actuator.cylinder.internal_leak_area`` and ``actuator.ehsv.area_gradient``
(the identification example's).

Both tools integrate the *same* vector field: fcsjax's scaled, flattened field (the states divided by
their reference scales, :func:`fcsjax.solve.simulate.scaled_field`, flattened with ``ravel_pytree``). The
CasADi side is not a hand transcription: :func:`to_casadi` traces the JAX function with
``jax.make_jaxpr`` and evaluates the jaxpr with a small interpreter over numpy object arrays of
``casadi.SX`` scalars, so every number comes from fcsjax's parameter objects at run time and the two
cannot drift apart (tests/test_peers.py checks field and Jacobian against JAX to ~1e-12).

CVODES as an expert sets it up for this stiff, lightly damped problem (:func:`cvodes_options`): BDF with
Newton iterations, maximum order 2 (CasADi's ``max_order``, CVodeSetMaxOrd; BDF orders 3-5 are not
A-stable and the plant's lightly damped modes lie near the imaginary axis: default CVODES, orders up to 5,
run once for the record, takes about 7x the steps here), a
dense direct linear solver (LAPACK LU) on the exact Jacobian that CasADi generates from the SX graph, the
same rtol/atol as fcsjax on the same scaled state, and a step budget that does not bind. The valve
current is a *parameter* of the CasADi field and the run is integrated piecewise, [0, 0.1] and [0.1, 1]
(a fresh CVODES start at the step, as scipy is driven in benchmarks/run.py), so that the field is smooth
within each piece. CVODES starts from the equilibrium found by CasADi's Newton rootfinder on the same
field (so that derivatives through the initial state are included on both sides, as ``jacfwd`` of
:func:`fcsjax.solve.simulate.simulate_arrays` includes them). The parameters enter the CasADi function
scaled by their nominal values (s = u / u_nominal), so that the sensitivities CVODES integrates are O(1)
under the same absolute tolerance; the Jacobians are reported in SI for both tools.

CVODES's sensitivities are CasADi's: ``casadi.jacobian`` of the integrators' outputs with respect to the
parameters, which CasADi evaluates in forward mode by integrating the forward sensitivity equations as an
augmented ODE (the state and three tangent copies) with CVODES, the Newton matrix of the state factorised
once per setup and reused for the tangent blocks (CasADi's own scheme, not CVODES's CVodeSens module; the
tangents take part in the error control). CasADi's ``second_order_correction`` (on by default) is turned
off for the headline figure: it costs 3x the time here for the same accuracy (both are written).

Keys written (times in seconds, compiled/warm, median of repeats; ratios are fcsjax / CVODES):
- ``peer_forward_s``: fcsjax ``simulate_arrays`` with ``SolverConfig(solver=...)``, equilibrium included
  (``--jacobian-reuse N``: ``SolverConfig(jacobian_reuse=N)``, the W-method's Jacobian kept up to N steps, in
  every fcsjax figure; ``fcsjax_jacobian_reuse`` records it);
  ``peer_cvodes_s``: CVODES at the same nominal tolerance (rtol = atol = 1e-6), rootfinder included;
  ``peer_cvodes_default_s``: default CVODES (BDF, orders up to 5), once;
  ``peer_cvodes_equal_accuracy_s`` at ``peer_cvodes_equal_accuracy_tol``: the loosest tolerance of a
  ladder (rtol = atol from 1e-4 down, refined by bisection in log(tol)) at which CVODES's errors in x_p *and* in the pressures are no larger
  than fcsjax's at 1e-6 (``*_xp_only_tol`` / ``*_p_only_tol``: each alone; ``peer_cvodes_ladder``: all runs);
- ``peer_jacobian_s``: fcsjax trajectory with its 3-column ``jax.jacfwd`` (``adjoint="forward"``) of x_p,
  p_a, p_b; ``peer_cvodes_sensitivity_s``: the CVODES trajectory and the same Jacobian
  (``peer_cvodes_sensitivity_only_s``: the Jacobian output alone);
- ``peer_batch256_per_sample_s``: fcsjax vmapped over ``peer_batch_size`` parameter sets (each parameter
  +-20 % uniform), per sample; ``peer_cvodes_batch_per_sample_s``: CVODES serially over the same sets;
  ``peer_cvodes_batch_thread_per_sample_s``: CasADi's ``map`` with thread parallelism over the cores;
- ``compile_forward_s``, ``compile_jacobian_s``: fcsjax's cold compile (first call less the warm call).
  fcsjax's forward and Jacobian figures are each measured in a fresh subprocess with ``FCSJAX_CACHE_DIR=``
  (no persistent cache): the cold call, then the warm repeats;
- steps of each tool; errors against the tight reference, CVODES with BDF orders up to 5 at rtol = atol =
  1e-10 (checked against fcsjax's rodas3 at 1e-10, ``references_agree_*``; with ``--quick`` its trajectory
  only): ``*_err_xp`` max |x_p - x_p ref| over the full stroke (2 x half stroke), ``*_err_p`` max |p_a, p_b -
  ref| over the supply pressure; ``*_sens_err``: the largest of max_t |J - J ref| / max_t |J ref| over the
  columns (parameters) and outputs (x_p, p_a, p_b), and ``*_sens_err_by_column`` per parameter.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import platform
import subprocess
import sys
import time

if __package__ in (None, ""):  # run as a script (python benchmarks/peers.py): the repository's root on the path
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# fcsjax before JAX (equinox imports it): fcsjax then sizes XLA's CPU thread pool (NPROC=1 for one device);
# imported after, the pool was XLA's default: the forward run took 68.2 against 37.2 ms (runs back to back,
# 2 shared cores, 2026-12-25; CVODES 22.0 and 22.5 ms).
import fcsjax  # noqa: E402, F401, I001  (64-bit floats, the thread pool)
import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

from benchmarks.casadi_jaxpr import to_casadi  # noqa: E402
from benchmarks.run import _timed  # noqa: E402  (the median wall time of a call)
from fcsjax.physics import units  # noqa: E402
from fcsjax.physics.params import as_arrays, get  # noqa: E402
from fcsjax.physics.signals import Constant, Step  # noqa: E402
from fcsjax.physics.system import Rig, RigInputs, RigParams  # noqa: E402
from fcsjax.solve.simulate import SolverConfig, equilibrium, scaled_field, simulate_arrays  # noqa: E402

PATHS = ("actuator.fluid.bulk_modulus", "actuator.cylinder.internal_leak_area", "actuator.ehsv.area_gradient")
OUTPUTS = ("xp_1", "p_a_1", "p_b_1")  # the outputs differentiated (ram position, chamber pressures)
NOMINAL_TOL = 1e-6
TIGHT_TOL = 1e-10
# CVODES tolerances tried for the equal-accuracy figure, loosest first.
LADDER = (1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 3e-8, 1e-8, 3e-9, 1e-9)
MAX_NUM_STEPS = 1_000_000  # CVODES's budget per output interval: never the limit here


# --------------------------------------------------------------------------------------------------
# The case
# --------------------------------------------------------------------------------------------------


def set_params(params, u):
    """``params`` with the three parameters of :data:`PATHS` set to ``u`` (differentiable)."""
    return eqx.tree_at(lambda q: (q.actuator.fluid.bulk_modulus, q.actuator.cylinder.internal_leak_area,
                                  q.actuator.ehsv.area_gradient), params, (u[0], u[1], u[2]))


def rig_case(n_ts=1001, t1=1.0, step_time=0.1):
    """The rig, its parameters and inputs (as arrays) and the save times (the benchmark's case by default)."""
    p = RigParams()
    p = eqx.tree_at(lambda q: (q.actuator.supply.pressure, q.load.stiffness), p, (3000 * units.PSI, 2e6))
    inputs = RigInputs(current=Step(step_time, 0.004))
    return Rig(), as_arrays(p), as_arrays(inputs), jnp.linspace(0.0, t1, n_ts)


def nominal(params):
    return np.array([float(get(params, path)) for path in PATHS])


class Field:
    """fcsjax's scaled, flat vector field of the rig with the three parameters as an argument.

    ``g(t, z, u)``: the field with the case's inputs; ``g_current(t, z, u, current)``: the same with the
    valve current a constant argument (what CasADi integrates piecewise). ``z`` is the vector of
    scaled states, ``u`` the three parameters in SI.
    """

    def __init__(self, system, params, inputs):
        self.system, self.params, self.inputs = system, params, inputs
        self.scale = system.scales(params)
        # The scales must not depend on the parameters varied (fcsjax stops their gradient anyway).
        u0 = nominal(params)
        other = system.scales(set_params(params, jnp.asarray(1.3 * u0)))
        assert all(bool(jnp.all(a == b)) for a, b in zip(jax.tree.leaves(self.scale), jax.tree.leaves(other)))
        z, self.unravel = ravel_pytree(jax.tree.map(jnp.divide, system.guess(0.0, params, inputs), self.scale))
        self.z_guess = np.asarray(z)
        self.n = z.size
        self.u_nominal = u0
        # One name per element of z: a leaf's path, with the flat index for a leaf of several
        # elements (the lines' modal states: ``actuator.supply_line[0]``, ...).
        self.names = []
        for path, leaf in jax.tree_util.tree_flatten_with_path(self.unravel(z))[0]:
            name = ".".join(str(getattr(k, "name", k)) for k in path)
            size = int(np.size(leaf))
            self.names += [name] if size == 1 else [f"{name}[{j}]" for j in range(size)]
        assert len(self.names) == self.n
        self._field = scaled_field(system)

    def g(self, t, z, u):
        return ravel_pytree(self._field(t, self.unravel(z), (set_params(self.params, u), self.inputs, self.scale)))[0]

    def g_current(self, t, z, u, current):
        inputs = eqx.tree_at(lambda i: i.current, self.inputs, Constant(current))
        return ravel_pytree(self._field(t, self.unravel(z), (set_params(self.params, u), inputs, self.scale)))[0]

    def index(self, name):
        return self.names.index(name)

    def quantities(self, zs):
        """Scaled states (n, n_states) -> x_p (m) and the chamber pressures p_a, p_b (Pa) over time."""
        zs = np.asarray(zs)
        a = self.scale.actuator
        return {"xp_1": zs[:, self.index("actuator.x_p")] * float(a.x_p),
                    "p_a_1": zs[:, self.index("actuator.p_a")] * float(a.p_a),
                    "p_b_1": zs[:, self.index("actuator.p_b")] * float(a.p_b)}


# --------------------------------------------------------------------------------------------------
# CVODES through CasADi
# --------------------------------------------------------------------------------------------------


def cvodes_options(tol, max_order=2, linear_solver="lapacklu"):
    """What an expert sets for this stiff, lightly damped problem (``max_order=None``: CVODES's default 5)."""
    opts = {"linear_multistep_method": "bdf", "nonlinear_solver_iteration": "newton", "newton_scheme": "direct",
            "linear_solver": linear_solver, "reltol": tol, "abstol": tol, "max_num_steps": MAX_NUM_STEPS,
            "disable_internal_warnings": True}
    if max_order is not None:
        opts["max_order"] = max_order
    return opts


class CasadiRig:
    """The rig's scaled field in CasADi and CVODES runs on it, piecewise between the current's jumps.

    ``f(t, z, s, current)``: the field with the parameters scaled by their nominal values (u = s u_nominal).
    """

    def __init__(self, field: Field, ts):
        import casadi as ca
        self.field = field
        self.ca = ca
        u0 = field.u_nominal
        (t, z, s, c), (rhs,) = to_casadi(lambda t, z, s, c: field.g_current(t, z, s * u0, c),
                                         0.0, field.z_guess, np.ones(3), 0.0, names=["t", "z", "s", "current"])
        self.t, self.z, self.s, self.c, self.rhs = t, z, s, c, rhs
        self.f = ca.Function("rig_field", [t, z, s, c], [rhs], ["t", "z", "s", "current"], ["zdot"])
        self.ts = np.asarray(ts, dtype=float)
        cur = field.inputs.current
        if not isinstance(cur, Step):
            raise TypeError("CasadiRig integrates piecewise-constant current: a Step")
        jump = float(cur.time)
        t0, t1 = self.ts[0], self.ts[-1]
        edges = [t0] + ([jump] if t0 < jump < t1 else []) + [t1]
        self.pieces = []  # (t0, output times, how many of them are save times, current)
        for a, b in itertools.pairwise(edges):
            sel = self.ts[(self.ts > a) & (self.ts <= b)]
            tout = sel if sel.size and sel[-1] == b else np.append(sel, b)
            current = float(cur(0.5 * (a + b)))
            self.pieces.append((float(a), tout, sel.size, current))
        self.current0 = float(cur(t0))
        # The equilibrium at t0 by Newton on the same field (exact Jacobian); derivatives through it by
        # the implicit function theorem (CasADi's rootfinder).
        g0 = ca.substitute(rhs, t, ca.DM(t0))
        self.rootfinder = ca.rootfinder("equilibrium", "newton", {"x": z, "p": ca.vertcat(s, c), "g": g0},
                                        {"abstol": 1e-13, "abstolStep": 1e-13, "max_iter": 100, "error_on_fail": True})
        self._cache = {}

    def integrators(self, tol, max_order=2, extra=None):
        """One CVODES integrator per piece (cached), with :func:`cvodes_options` and ``extra`` options."""
        key = (tol, max_order, tuple(sorted((extra or {}).items())))
        if key not in self._cache:
            ca = self.ca
            dae = {"t": self.t, "x": self.z, "p": ca.vertcat(self.s, self.c), "ode": self.rhs}
            opts = {**cvodes_options(tol, max_order), **(extra or {})}
            self._cache[key] = [ca.integrator(f"cvodes_{k}", "cvodes", dae, a, tout.tolist(), opts)
                                for k, (a, tout, _, _) in enumerate(self.pieces)]
        return self._cache[key]

    def equilibrium(self, s):
        return self.rootfinder(self.field.z_guess, self.ca.vertcat(s, self.current0))

    def run(self, s, tol, max_order=2):
        """States (n_ts, n_states) at ``ts`` and CVODES's step counts, by direct calls (the stats per piece)."""
        ca = self.ca
        z = self.equilibrium(s)
        out, steps = [np.asarray(z).reshape(1, -1)], 0
        for integ, (_, _, n_save, current) in zip(self.integrators(tol, max_order), self.pieces):
            xf = integ(x0=z, p=ca.vertcat(s, current))["xf"]
            steps += int(integ.stats()["nsteps"])
            xf = np.asarray(xf)
            out.append(xf[:, :n_save].T)
            z = xf[:, -1]
        return np.concatenate(out), steps

    def trajectory(self, tol, max_order=2, with_jacobian=False, extra=None):
        """One CasADi Function of the scaled parameters ``s``: the states (n_states x n_ts) and, if asked, the
        Jacobian of x_p, p_a, p_b (3 n_ts, time fastest) with respect to ``s``."""
        ca = self.ca
        s = ca.MX.sym("s", 3)
        z = self.rootfinder(self.field.z_guess, ca.vertcat(s, self.current0))
        cols = [z]
        for integ, (_, _, n_save, current) in zip(self.integrators(tol, max_order, extra), self.pieces):
            xf = integ(x0=z, p=ca.vertcat(s, current))["xf"]
            cols.append(xf[:, :n_save])
            z = xf[:, -1]
        X = ca.horzcat(*cols)
        outs = [X]
        if with_jacobian:
            rows = [self.field.index(n) for n in ("actuator.x_p", "actuator.p_a", "actuator.p_b")]
            sel = ca.vertcat(*[X[r, :].T for r in rows])
            outs = [X, ca.jacobian(sel, s)]
        return ca.Function("cvodes_trajectory", [s], outs)

    def jacobian_si(self, J):
        """The CasADi Jacobian (3 n_ts x 3, w.r.t. s, scaled state) -> dict output -> (n_ts, 3) in SI."""
        J = np.asarray(J)
        n = self.ts.size
        a = self.field.scale.actuator
        sc = {"xp_1": float(a.x_p), "p_a_1": float(a.p_a), "p_b_1": float(a.p_b)}
        return {k: J[i * n:(i + 1) * n] * sc[k] / self.field.u_nominal for i, k in enumerate(OUTPUTS)}


# --------------------------------------------------------------------------------------------------
# fcsjax
# --------------------------------------------------------------------------------------------------


def fcsjax_outputs(system, params, inputs, ts, config, u):
    tr = simulate_arrays(system, set_params(params, u), inputs, ts, None, config)
    return jnp.stack([tr.outputs[k] for k in OUTPUTS]), tr.num_steps


def fcsjax_jacobian_fn(system, params, inputs, ts, config):
    """Jitted ``u -> (outputs (3, n_ts), steps, Jacobian (3, n_ts, 3))`` by one ``jax.jacfwd`` pass. The
    parameter and input trees are arguments of the compiled function, as in the fits (closed over as
    constants, XLA would spend its compile time folding them)."""

    @jax.jit
    def run(u, params, inputs, ts):
        def f(v):
            out, steps = fcsjax_outputs(system, params, inputs, ts, config, v)
            return out, (out, steps)

        J, (out, steps) = jax.jacfwd(f, has_aux=True)(u)
        return out, steps, J

    return lambda u: run(u, params, inputs, ts)


def _jac_dict(J):
    J = np.asarray(J)
    return {k: J[i] for i, k in enumerate(OUTPUTS)}


def _out_dict(out):
    out = np.asarray(out)
    return {k: out[i] for i, k in enumerate(OUTPUTS)}


def errors(q, ref, stroke, supply):
    """Max errors of x_p over the full stroke and of p_a, p_b over the supply pressure."""
    e_x = float(np.max(np.abs(q["xp_1"] - ref["xp_1"]))) / stroke
    e_p = max(float(np.max(np.abs(q[k] - ref[k]))) for k in ("p_a_1", "p_b_1")) / supply
    return e_x, e_p


def sens_error(J, Jref):
    """Largest over outputs and parameters of max_t |J - Jref| / max_t |Jref|."""
    worst = 0.0
    for k in OUTPUTS:
        a, b = np.asarray(J[k]), np.asarray(Jref[k])
        for j in range(b.shape[1]):
            worst = max(worst, float(np.max(np.abs(a[:, j] - b[:, j])) / np.max(np.abs(b[:, j]))))
    return worst


def sens_error_by_column(J, Jref):
    """The same error per parameter (the worst output), keyed by parameter path."""
    out = {}
    for j, path in enumerate(PATHS):
        out[path] = max(float(np.max(np.abs(np.asarray(J[k])[:, j] - np.asarray(Jref[k])[:, j]))
                              / np.max(np.abs(np.asarray(Jref[k])[:, j]))) for k in OUTPUTS)
    return out


def _config(solver, jacobian_reuse=1, **kw):
    kw["jacobian_reuse"] = jacobian_reuse
    return SolverConfig(**kw) if solver is None else SolverConfig(solver=solver, **kw)


def fcsjax_child(which, solver, repeats, out_path, jacobian_reuse=1):
    """Run in a fresh process (``FCSJAX_CACHE_DIR=``, so no persistent compilation cache): the cold first
    call (trace, compile, run), then the warm median; times as JSON on stdout, outputs into ``out_path``."""
    system, params, inputs, ts = rig_case()
    u0 = jnp.asarray(nominal(params))
    if which == "forward":
        config = _config(solver, jacobian_reuse)

        def run():
            return simulate_arrays(system, params, inputs, ts, None, config).outputs["xp_1"]
    else:
        jac = fcsjax_jacobian_fn(system, params, inputs, ts, _config(solver, jacobian_reuse, adjoint="forward"))

        def run():
            return jac(u0)

    t = time.perf_counter()
    jax.block_until_ready(run())
    first = time.perf_counter() - t
    warm = _timed(run, repeats)
    if which == "forward":
        tr = simulate_arrays(system, params, inputs, ts, None, config)
        ok = bool(tr.ok) and bool(tr.equilibrium_ok)
        out, steps, J = jnp.stack([tr.outputs[k] for k in OUTPUTS]), tr.num_steps, jnp.zeros(0)
    else:
        out, steps, J = jac(u0)
        ok = bool(jnp.all(jnp.isfinite(J)))
    np.savez(out_path, out=np.asarray(out), J=np.asarray(J))
    print(json.dumps({"first": first, "warm": warm, "steps": int(steps), "ok": ok}))


def run_fcsjax_child(which, solver, repeats, jacobian_reuse=1):
    """:func:`fcsjax_child` in a subprocess: its times (``compile`` = first call less warm call) and outputs."""
    import tempfile

    env = {**os.environ, "FCSJAX_CACHE_DIR": ""}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "out.npz")
        cmd = [sys.executable, os.path.abspath(__file__), "--child", which, "--child-out", path,
               "--child-repeats", str(repeats), "--jacobian-reuse", str(jacobian_reuse)] + (
                   ["--solver", solver] if solver is not None else [])
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        if r.returncode != 0:
            raise RuntimeError(f"fcsjax {which} child failed:\n{r.stderr[-3000:]}")
        info = json.loads(r.stdout.strip().splitlines()[-1])
        data = np.load(path)
        info["out"], info["J"] = data["out"], data["J"]
    info["compile"] = info["first"] - info["warm"]
    if not info["ok"]:
        raise RuntimeError(f"fcsjax {which} run did not succeed")
    return info


# --------------------------------------------------------------------------------------------------
# The benchmark
# --------------------------------------------------------------------------------------------------


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the figures to this JSON file")
    ap.add_argument("--quick", action="store_true", help="fewer repeats, a batch of 16 instead of 256")
    ap.add_argument("--solver", default=None, help="fcsjax solver (SolverConfig(solver=...)); default: SolverConfig()'s")
    ap.add_argument("--jacobian-reuse", type=int, default=1,
                    help="SolverConfig(jacobian_reuse=N): the W-method's Jacobian kept up to N steps (default 1)")
    ap.add_argument("--child", choices=("forward", "jacobian"), help=argparse.SUPPRESS)
    ap.add_argument("--child-out", help=argparse.SUPPRESS)
    ap.add_argument("--child-repeats", type=int, default=5, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        fcsjax_child(args.child, args.solver, args.child_repeats, args.child_out, args.jacobian_reuse)
        return
    import casadi as ca

    repeats = 2 if args.quick else 5
    nbatch = 16 if args.quick else 256
    config = _config(args.solver, args.jacobian_reuse)
    solver = config.solver
    sens_opts = {"second_order_correction": False}
    res = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(), "cpu_count": os.cpu_count(),
           "jax": jax.__version__, "casadi": ca.__version__, "fcsjax_solver": solver,
           "fcsjax_jacobian_reuse": config.jacobian_reuse, "quick": bool(args.quick),
           "repeats": repeats, "nominal_tol": NOMINAL_TOL, "tight_tol": TIGHT_TOL,
           "cvodes_options": {k: v for k, v in cvodes_options(NOMINAL_TOL).items() if k not in ("reltol", "abstol")},
           "cvodes_sensitivity_options": sens_opts}
    t_all = time.perf_counter()

    system, params, inputs, ts = rig_case()
    field = Field(system, params, inputs)
    u0 = field.u_nominal
    a = params.actuator
    stroke, supply = 2.0 * float(a.cylinder.half_stroke), float(a.supply.pressure)
    ones = np.ones(3)

    # ---- fcsjax forward and Jacobian, each in a fresh process: cold compile, then the warm median
    fwd = run_fcsjax_child("forward", args.solver, repeats, args.jacobian_reuse)
    res["peer_forward_s"], res["compile_forward_s"], res["peer_forward_steps"] = fwd["warm"], fwd["compile"], fwd["steps"]
    res["compile_forward_first_call_s"] = fwd["first"]
    print(f"fcsjax {solver} forward: {fwd['warm'] * 1e3:.1f} ms, {fwd['steps']} steps; cold compile "
          f"{fwd['compile']:.1f} s")
    jc = run_fcsjax_child("jacobian", args.solver, repeats, args.jacobian_reuse)
    res["peer_jacobian_s"], res["compile_jacobian_s"], res["peer_jacobian_steps"] = jc["warm"], jc["compile"], jc["steps"]
    res["compile_jacobian_first_call_s"] = jc["first"]
    print(f"fcsjax {solver} trajectory + jacfwd (3 columns): {jc['warm'] * 1e3:.1f} ms; cold compile "
          f"{jc['compile']:.1f} s")

    # ---- the CasADi transcription, the equilibrium and the tight CVODES reference
    t = time.perf_counter()
    crig = CasadiRig(field, ts)
    res["casadi_build_s"] = time.perf_counter() - t
    z_eq_jax = np.asarray(ravel_pytree(jax.tree.map(jnp.divide, equilibrium(system, params, inputs, 0.0)[0],
                                                    field.scale))[0])
    res["equilibrium_max_abs_diff_scaled"] = float(np.max(np.abs(np.asarray(crig.equilibrium(ones)).ravel()
                                                                 - z_eq_jax)))
    t = time.perf_counter()
    X_ref, J_ref = crig.trajectory(TIGHT_TOL, max_order=None, with_jacobian=True)(ones)
    res["reference_cvodes_s"] = time.perf_counter() - t
    ref = field.quantities(np.asarray(X_ref).T)
    Jref = crig.jacobian_si(J_ref)
    _, res["reference_cvodes_steps"] = crig.run(ones, TIGHT_TOL, max_order=None)
    res["reference"] = f"CVODES BDF orders 1-5 (default), rtol = atol = {TIGHT_TOL:g}, with sensitivities"
    print(f"reference: CVODES BDF orders 1-5 at rtol = atol = {TIGHT_TOL:g}: {res['reference_cvodes_steps']} steps; "
          f"{res['reference_cvodes_s']:.1f} s with sensitivities")

    res["peer_forward_err_xp"], res["peer_forward_err_p"] = errors(_out_dict(fwd["out"]), ref, stroke, supply)
    res["peer_jacobian_sens_err"] = sens_error(_jac_dict(jc["J"]), Jref)
    res["peer_jacobian_sens_err_by_column"] = sens_error_by_column(_jac_dict(jc["J"]), Jref)

    # ---- CVODES forward at the nominal tolerance, and default CVODES
    F = crig.trajectory(NOMINAL_TOL)
    F(ones)
    res["peer_cvodes_s"] = _timed(lambda: F(ones), repeats)
    Xc, res["peer_cvodes_steps"] = crig.run(ones, NOMINAL_TOL)
    res["cvodes_function_vs_direct_calls"] = float(np.max(np.abs(Xc - np.asarray(F(ones)).T)))
    res["peer_cvodes_err_xp"], res["peer_cvodes_err_p"] = errors(field.quantities(Xc), ref, stroke, supply)
    print(f"CVODES BDF-2 at {NOMINAL_TOL:g}: {res['peer_cvodes_s'] * 1e3:.2f} ms, {res['peer_cvodes_steps']} steps")
    Fd = crig.trajectory(NOMINAL_TOL, max_order=None)
    Fd(ones)
    res["peer_cvodes_default_s"] = _timed(lambda: Fd(ones), 1)
    Xd, res["peer_cvodes_default_steps"] = crig.run(ones, NOMINAL_TOL, max_order=None)
    res["peer_cvodes_default_err_xp"], res["peer_cvodes_default_err_p"] = errors(field.quantities(Xd), ref, stroke,
                                                                                  supply)

    # ---- CVODES at equal accuracy: the loosest tolerance of the ladder at which CVODES's errors are no
    # larger than fcsjax's at 1e-6, in x_p and in the pressures both (and for each alone, for the record)
    fx = (res["peer_forward_err_xp"], res["peer_forward_err_p"])
    ladder = []

    def cvodes_at(tol):
        Xl, steps = crig.run(ones, tol)
        e = errors(field.quantities(Xl), ref, stroke, supply)
        Fl = crig.trajectory(tol)
        Fl(ones)
        ladder.append({"tol": tol, "s": _timed(lambda: Fl(ones), repeats), "steps": steps,
                       "err_xp": e[0], "err_p": e[1]})
        return e[0] <= fx[0] and e[1] <= fx[1]

    failed = passed = None
    for tol in LADDER:
        if cvodes_at(tol):
            passed = tol
            break
        failed = tol
    # Refine between the last tolerance that missed and the first that met fcsjax's errors: three
    # bisections in log(tol), so the figure is not set by the ladder's spacing.
    if failed is not None and passed is not None:
        lo, hi = passed, failed
        for _ in range(3):
            mid = float(f"{np.sqrt(lo * hi):.3g}")
            if cvodes_at(mid):
                lo = mid
            else:
                hi = mid
    ladder.sort(key=lambda r: -r["tol"])
    res["peer_cvodes_ladder"] = ladder

    def loosest(ok):
        return next((r for r in ladder if ok(r)), None)

    chosen = loosest(lambda r: r["err_xp"] <= fx[0] and r["err_p"] <= fx[1])
    if chosen is None:
        chosen = ladder[-1]
        res["peer_cvodes_equal_accuracy_note"] = "no tolerance of the ladder reached fcsjax's errors: the tightest tried"
    res["peer_cvodes_equal_accuracy_criterion"] = (
        "the loosest tolerance tried (rtol = atol; a ladder from 1e-4 down, then 3 bisections in log(tol)) at which "
        "both err_xp and err_p are no larger than fcsjax's at 1e-6")
    res["peer_cvodes_equal_accuracy_tol"] = chosen["tol"]
    res["peer_cvodes_equal_accuracy_s"] = chosen["s"]
    res["peer_cvodes_equal_accuracy_steps"] = chosen["steps"]
    res["peer_cvodes_equal_accuracy_err_xp"], res["peer_cvodes_equal_accuracy_err_p"] = chosen["err_xp"], chosen["err_p"]
    for key, ok in (("xp", lambda r: r["err_xp"] <= fx[0]), ("p", lambda r: r["err_p"] <= fx[1])):
        r = loosest(ok)
        res[f"peer_cvodes_equal_accuracy_{key}_only_tol"] = None if r is None else r["tol"]
        res[f"peer_cvodes_equal_accuracy_{key}_only_s"] = None if r is None else r["s"]

    # ---- CVODES trajectory with forward sensitivities
    FJ = crig.trajectory(NOMINAL_TOL, with_jacobian=True, extra=sens_opts)
    FJ(ones)
    res["peer_cvodes_sensitivity_s"] = _timed(lambda: FJ(ones), repeats)
    res["peer_cvodes_sensitivity_method"] = (
        "casadi.jacobian of the CVODES integrators' outputs w.r.t. the (nominal-scaled) parameters: CasADi's forward "
        "mode, which integrates the forward sensitivity equations with CVODES as an augmented ODE (state + 3 "
        "tangents, all under the error control; second_order_correction off), the equilibrium's sensitivity by the "
        "implicit function theorem (rootfinder)")
    _, Js = FJ(ones)
    res["peer_cvodes_sens_err"] = sens_error(crig.jacobian_si(Js), Jref)
    res["peer_cvodes_sens_err_by_column"] = sens_error_by_column(crig.jacobian_si(Js), Jref)
    s_mx = ca.MX.sym("s", 3)
    J_only = ca.Function("J_only", [s_mx], [FJ(s_mx)[1]])
    J_only(ones)
    res["peer_cvodes_sensitivity_only_s"] = _timed(lambda: J_only(ones), repeats)
    FJ2 = crig.trajectory(NOMINAL_TOL, with_jacobian=True)  # CasADi's default: second-order correction on
    FJ2(ones)
    res["peer_cvodes_sensitivity_2nd_order_correction_s"] = _timed(lambda: FJ2(ones), 1)
    res["peer_cvodes_sensitivity_2nd_order_correction_sens_err"] = sens_error(crig.jacobian_si(FJ2(ones)[1]), Jref)
    print(f"CVODES trajectory + sensitivities: {res['peer_cvodes_sensitivity_s'] * 1e3:.1f} ms "
          f"(with CasADi's default second-order correction {res['peer_cvodes_sensitivity_2nd_order_correction_s'] * 1e3:.1f} ms)")

    # ---- fcsjax tight: the check of the reference (with --quick the trajectory only: its Jacobian's compile
    # alone takes about a minute here)
    cfg_tight = SolverConfig(solver="rodas3", rtol=TIGHT_TOL, atol=TIGHT_TOL, max_steps=400_000, adjoint="forward")
    t = time.perf_counter()
    if args.quick:
        tr_t = simulate_arrays(system, params, inputs, ts, None, cfg_tight)
        out_t = jax.block_until_ready(jnp.stack([tr_t.outputs[k] for k in OUTPUTS]))
        steps_t, J_t = tr_t.num_steps, None
    else:
        jac_tight = fcsjax_jacobian_fn(system, params, inputs, ts, cfg_tight)
        out_t, steps_t, J_t = jax.block_until_ready(jac_tight(jnp.asarray(u0)))
    res["reference_fcsjax_s_with_compile"] = time.perf_counter() - t
    res["reference_fcsjax"] = f"fcsjax {cfg_tight.solver}, rtol = atol = {TIGHT_TOL:g}" + ("" if args.quick else ", jacfwd")
    res["reference_fcsjax_steps"] = int(steps_t)
    e = errors(_out_dict(out_t), ref, stroke, supply)
    res["references_agree_err_xp"], res["references_agree_err_p"] = e
    res["references_agree_sens_err"] = None if J_t is None else sens_error(_jac_dict(J_t), Jref)
    sens = "not compared (--quick)" if J_t is None else f"{res['references_agree_sens_err']:.1e}"
    print(f"tight references, fcsjax {cfg_tight.solver} vs CVODES at {TIGHT_TOL:g}: x_p {e[0]:.1e} of stroke, "
          f"p {e[1]:.1e} of supply, sensitivities {sens}")

    # ---- batches over parameter sets (each parameter +-20 %, uniform)
    rng = np.random.default_rng(0)
    S = 1.0 + 0.2 * rng.uniform(-1.0, 1.0, size=(nbatch, 3))
    U = jnp.asarray(S * u0)
    # SolverConfig(batched=True): W factorised by the sparse LU, cheaper per sample under vmap.
    config_b = dataclasses.replace(config, batched=True)
    batched = jax.jit(jax.vmap(lambda u: simulate_arrays(system, set_params(params, u), inputs, ts, None,
                                                         config_b).outputs["xp_1"]))
    t = time.perf_counter()
    xb = np.asarray(jax.block_until_ready(batched(U)))
    res["peer_batch_first_call_s"] = time.perf_counter() - t
    assert np.all(np.isfinite(xb))
    tb = _timed(lambda: batched(U), max(1, repeats // 2))
    res["peer_batch_size"] = nbatch
    res["peer_batch256_per_sample_s"] = tb / nbatch
    t = time.perf_counter()
    xs_c = [np.asarray(F(ca.DM(S[k])))[field.index("actuator.x_p")] for k in range(nbatch)]
    res["peer_cvodes_batch_per_sample_s"] = (time.perf_counter() - t) / nbatch
    res["peer_batch_max_xp_diff_stroke"] = float(np.max(np.abs(np.stack(xs_c) * float(field.scale.actuator.x_p)
                                                               - xb))) / stroke
    nthreads = os.cpu_count() or 1
    Fm = F.map(nbatch, "thread", nthreads)
    Fm(ca.DM(S.T))
    t = time.perf_counter()
    Fm(ca.DM(S.T))
    res["peer_cvodes_batch_thread_per_sample_s"] = (time.perf_counter() - t) / nbatch
    res["peer_cvodes_batch_threads"] = nthreads
    print(f"batch of {nbatch}: fcsjax {res['peer_batch256_per_sample_s'] * 1e3:.2f} ms/sample, CVODES serial "
          f"{res['peer_cvodes_batch_per_sample_s'] * 1e3:.2f} ms/sample, {nthreads} threads "
          f"{res['peer_cvodes_batch_thread_per_sample_s'] * 1e3:.2f} ms/sample")

    # ---- ratios fcsjax / CVODES
    res["ratio_forward_vs_cvodes"] = res["peer_forward_s"] / res["peer_cvodes_s"]
    res["ratio_forward_vs_cvodes_equal_accuracy"] = res["peer_forward_s"] / res["peer_cvodes_equal_accuracy_s"]
    res["ratio_forward_vs_cvodes_default"] = res["peer_forward_s"] / res["peer_cvodes_default_s"]
    res["ratio_jacobian_vs_cvodes_sensitivity"] = res["peer_jacobian_s"] / res["peer_cvodes_sensitivity_s"]
    res["ratio_batch_vs_cvodes_batch"] = res["peer_batch256_per_sample_s"] / res["peer_cvodes_batch_per_sample_s"]
    res["ratio_batch_vs_cvodes_batch_thread"] = (res["peer_batch256_per_sample_s"]
                                                 / res["peer_cvodes_batch_thread_per_sample_s"])
    res["total_wall_s"] = time.perf_counter() - t_all
    table(res)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)


def table(res):
    def ms(k):
        return f"{res[k] * 1e3:10.2f}"

    solver = res["fcsjax_solver"]
    if res.get("fcsjax_jacobian_reuse", 1) > 1:
        solver += f", J kept {res['fcsjax_jacobian_reuse']}"
    rows = [
        ("forward, tol 1e-6", f"fcsjax {solver}", ms("peer_forward_s"), res["peer_forward_steps"],
         res["peer_forward_err_xp"], res["peer_forward_err_p"]),
        ("", "CVODES BDF-2", ms("peer_cvodes_s"), res["peer_cvodes_steps"], res["peer_cvodes_err_xp"],
         res["peer_cvodes_err_p"]),
        ("", "CVODES default (order<=5)", ms("peer_cvodes_default_s"), res["peer_cvodes_default_steps"],
         res["peer_cvodes_default_err_xp"], res["peer_cvodes_default_err_p"]),
        ("equal accuracy", f"CVODES BDF-2 tol {res['peer_cvodes_equal_accuracy_tol']:g}",
         ms("peer_cvodes_equal_accuracy_s"), res["peer_cvodes_equal_accuracy_steps"],
         res["peer_cvodes_equal_accuracy_err_xp"], res["peer_cvodes_equal_accuracy_err_p"]),
    ]
    print()
    print(f"{'case':18s} {'tool':28s} {'ms':>10s} {'steps':>7s} {'err x_p/stroke':>15s} {'err p/supply':>13s}")
    for r in rows:
        print(f"{r[0]:18s} {r[1]:28s} {r[2]} {r[3]:7d} {r[4]:15.2e} {r[5]:13.2e}")
    print(f"{'traj + 3-col jac':18s} {'fcsjax jacfwd':28s} {ms('peer_jacobian_s')} {res['peer_jacobian_steps']:7d}"
          f"   sens err {res['peer_jacobian_sens_err']:.2e}")
    print(f"{'':18s} {'CVODES + sensitivities':28s} {ms('peer_cvodes_sensitivity_s')} {'':7s}"
          f"   sens err {res['peer_cvodes_sens_err']:.2e}")
    print(f"{'':18s} {'  (Jacobian output only)':28s} {ms('peer_cvodes_sensitivity_only_s')}")
    print(f"{'':18s} {'  (2nd-order correction on)':28s} {ms('peer_cvodes_sensitivity_2nd_order_correction_s')} "
          f"{'':7s}   sens err {res['peer_cvodes_sensitivity_2nd_order_correction_sens_err']:.2e}")
    sens = "n/a (--quick)" if res["references_agree_sens_err"] is None else f"{res['references_agree_sens_err']:.1e}"
    n = res["peer_batch_size"]
    print(f"{f'batch {n}, /sample':18s} {'fcsjax vmap':28s} {ms('peer_batch256_per_sample_s')}")
    print(f"{'':18s} {'CVODES serial':28s} {ms('peer_cvodes_batch_per_sample_s')}")
    threads = f"CVODES map, {res['peer_cvodes_batch_threads']} threads"
    print(f"{'':18s} {threads:28s} {ms('peer_cvodes_batch_thread_per_sample_s')}")
    print(f"fcsjax cold compile (fresh process, no cache): forward {res['compile_forward_s']:.1f} s, "
          f"jacobian {res['compile_jacobian_s']:.1f} s")
    print(f"reference: {res['reference']}; {res['reference_fcsjax']} agrees with it to x_p "
          f"{res['references_agree_err_xp']:.1e} of stroke, p {res['references_agree_err_p']:.1e} of supply, "
          f"sensitivities {sens}; the equilibria differ by "
          f"{res['equilibrium_max_abs_diff_scaled']:.1e} (scaled state)")
    print("ratios fcsjax/CVODES: forward {:.2f}, at equal accuracy {:.2f}, vs default CVODES {:.2f}, jacobian {:.2f}, "
          "batch {:.2f} (vs threads {:.2f})".format(
              res["ratio_forward_vs_cvodes"], res["ratio_forward_vs_cvodes_equal_accuracy"],
              res["ratio_forward_vs_cvodes_default"], res["ratio_jacobian_vs_cvodes_sensitivity"],
              res["ratio_batch_vs_cvodes_batch"], res["ratio_batch_vs_cvodes_batch_thread"]))
    print(f"total {res['total_wall_s']:.0f} s")


if __name__ == "__main__":
    main()
