"""The diffrax trajectory against scipy's LSODA and Radau on the *same* vector field.

Both integrate ``fcsjax.solve.simulate.scaled_field(ActiveActive())`` (the O(1)-scaled state, flattened with
``ravel_pytree``), from the same powered equilibrium (the trajectory's state at ``ts[0]``), scipy with the
exact Jacobian from ``jax.jacfwd`` and rtol 1e-9 / atol 1e-12, piecewise between the inputs'
discontinuities (on each piece the inputs are evaluated at most one ulp before the piece's end, as
diffrax does when it steps onto a jump).

Cases: (a) a 2 mA valve-current step on both actuators at 50 ms; (b) a 2 mA, 5 Hz sine current on both
plus a 2 kN m hinge-moment step at 100 ms. Both use one input structure, so that each solver
configuration compiles once.

Tolerances asserted (the scaled state has reference scales 50 mm for the rams, 0.5 rad for the surface,
the supply pressure, 3000 psi, for the chambers; the solver's rtol = atol = tol acts on it):

* default tol 1e-6: 5e-5 mm, 5e-5 deg, 0.1 psi. The local tolerance is 1e-6 of the scale (5e-5 mm,
  3e-5 deg, 3e-3 psi); the global error measured is ~6e-6 mm, ~1e-5 deg, ~0.02 psi (pressures settle
  fast and carry the local error of the last steps, a few times the local tolerance).
* tight tol 1e-8: 1e-6 mm, 1e-6 deg, 2e-3 psi, and every quantity at least 20x closer than at 1e-6
  (measured ~90x: a third-order method, error ~ tol).
* the references themselves (rtol 1e-9) agree with each other far below the tight tolerances.
"""

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
from jax.flatten_util import ravel_pytree

import fcsjax
from fcsjax import ActiveActive, Params, PlantInputs, Sine, SolverConfig, Step, Sum
from fcsjax.physics.params import as_arrays
from fcsjax.solve.simulate import scaled_field

PSI = 6894.757293168361
N_TS = 61  # the same number of save times everywhere, so that simulate compiles once per configuration
T_FAST = 0.2
T_SLOW = 0.5
TIGHT = SolverConfig(rtol=1e-8, atol=1e-8)


def plant_inputs(step=0.0, amplitude=0.0, hinge=0.0, frequency=5.0, step_time=0.05, hinge_time=0.1):
    """Both cases in one input structure: a current step plus a sine on both actuators, a hinge step."""
    current = Sum((Step(time=step_time, after=step), Sine(amplitude=amplitude, frequency=frequency, start=0.0)))
    return PlantInputs(current=(current, current), hinge_moment=Step(time=hinge_time, after=hinge))


CASES = {
    "step": dict(step=0.002),  # (a) 2 mA current step on both actuators at 50 ms
    "sine+hinge": dict(amplitude=0.002, hinge=2000.0),  # (b) 2 mA 5 Hz sine, 2 kN m hinge step at 100 ms
}
TOLERANCES = {  # max |ours - reference|: ram positions (mm), surface angle (deg), chamber pressures (psi)
    "default": dict(x_mm=5e-5, theta_deg=5e-5, p_psi=0.1),
    "tight": dict(x_mm=1e-6, theta_deg=1e-6, p_psi=2e-3),
}


class Field:
    """The scaled vector field and its Jacobian as jitted numpy-in, numpy-out functions for scipy."""

    def __init__(self):
        self.system = ActiveActive()
        self.params = as_arrays(Params())
        self.scale = self.system.scales(self.params)
        field = scaled_field(self.system)
        template = as_arrays(plant_inputs())
        y_template = self.system.guess(0.0, self.params, template)
        _, self.unravel_z = ravel_pytree(jax.tree.map(jnp.divide, y_template, self.scale))
        _, self.unravel_args = ravel_pytree((self.params, template, self.scale))

        def f(t, v, av):
            return ravel_pytree(field(t, self.unravel_z(v), self.unravel_args(av)))[0]

        # args travel as one flat vector: one compilation for every input value, cheap dispatch
        self.f = jax.jit(f)
        self.jac = jax.jit(jax.jacfwd(f, argnums=1))

    def args(self, inputs):
        return ravel_pytree((self.params, as_arrays(inputs), self.scale))[0]

    def scaled(self, y):
        return np.asarray(ravel_pytree(jax.tree.map(jnp.divide, y, self.scale))[0])

    def unscale(self, zs):
        """Flat scaled states (n, 32) -> the State tree in SI with a leading time axis."""
        return jax.vmap(lambda z: jax.tree.map(jnp.multiply, self.unravel_z(z), self.scale))(jnp.asarray(zs))


def scipy_reference(fld: Field, inputs, ts, y0, method, rtol=1e-9, atol=1e-12):
    """Integrate with scipy piecewise between the inputs' discontinuities; the states at ``ts`` (SI)."""
    av = fld.args(inputs)
    t0, t1 = float(ts[0]), float(ts[-1])
    jumps = np.asarray(fld.system.jump_times(as_arrays(inputs)), dtype=float)
    breaks = np.unique(np.concatenate([[t0, t1], jumps[(jumps > t0) & (jumps < t1)]]))
    v = fld.scaled(y0)
    out = {}
    for a, b in zip(breaks[:-1], breaks[1:]):
        b_minus = float(np.nextafter(b, a))  # the inputs' left limit at the piece's end

        def f(t, v, b_minus=b_minus):
            return np.asarray(fld.f(min(t, b_minus), v, av))

        def jac(t, v, b_minus=b_minus):
            return np.asarray(fld.jac(min(t, b_minus), v, av))

        t_eval = ts[(ts >= a) & (ts <= b)]
        sol = scipy.integrate.solve_ivp(f, (a, b), v, method=method, t_eval=t_eval, rtol=rtol, atol=atol, jac=jac)
        assert sol.success, f"scipy {method} failed on [{a}, {b}]: {sol.message}"
        for t, z in zip(sol.t, sol.y.T):
            out[float(t)] = z
        assert sol.t[-1] == b
        v = sol.y[:, -1]
    return fld.unscale(np.stack([out[float(t)] for t in ts]))


def quantities(states):
    """Ram positions (mm), surface angle (deg), chamber pressures (psi) as numpy arrays over time."""
    a = states.actuators
    return dict(x_mm=np.asarray(a.x_p) * 1e3, theta_deg=np.degrees(np.asarray(states.surface.theta)),
                p_psi=np.concatenate([np.asarray(a.p_a), np.asarray(a.p_b)], axis=-1) / PSI)


def max_diffs(ours, ref):
    q, r = quantities(ours), quantities(ref)
    return {k: float(np.max(np.abs(q[k] - r[k]))) for k in q}


class Comparison:
    """Our trajectories (default and tight tolerances) and scipy references, computed once per case."""

    def __init__(self, t1):
        self.field = Field()
        self.ts = np.linspace(0.0, t1, N_TS)
        self._cache = {}

    def ours(self, case, which):
        key = ("ours", case, which)
        if key not in self._cache:
            config = SolverConfig() if which == "default" else TIGHT
            tr = fcsjax.simulate(Params(), plant_inputs(**CASES[case]), self.ts, config=config)
            assert bool(tr.ok) and bool(tr.equilibrium_ok)
            self._cache[key] = tr
        return self._cache[key]

    def reference(self, case, method):
        key = ("ref", case, method)
        if key not in self._cache:
            y0 = jax.tree.map(lambda x: x[0], self.ours(case, "default").states)
            start = time.perf_counter()
            self._cache[key] = scipy_reference(self.field, plant_inputs(**CASES[case]), self.ts, y0, method)
            print(f"scipy {method} on {case} over {self.ts[-1]} s: {time.perf_counter() - start:.1f} s")
        return self._cache[key]


@pytest.fixture(scope="module")
def fast():
    return Comparison(T_FAST)


def test_start_is_the_equilibrium(fast):
    tr = fast.ours("sine+hinge", "default")
    y0 = jax.tree.map(lambda x: x[0], tr.states)
    fld = fast.field
    rates = np.asarray(fld.f(0.0, fld.scaled(y0), fld.args(plant_inputs(**CASES["sine+hinge"]))))
    assert np.max(np.abs(rates)) < 1e-6  # scaled rates, 1/s: the state does not move
    # both cases start from the same state: the inputs are all zero at t = 0
    y0_step = jax.tree.map(lambda x: x[0], fast.ours("step", "default").states)
    np.testing.assert_array_equal(fld.scaled(y0), fld.scaled(y0_step))


def check_against(cmp, case, method):
    ref = cmp.reference(case, method)
    d_default = max_diffs(cmp.ours(case, "default").states, ref)
    d_tight = max_diffs(cmp.ours(case, "tight").states, ref)
    span = {k: float(np.ptp(v)) for k, v in quantities(ref).items()}
    print(f"{case} vs {method}: rtol 1e-6 {d_default}; rtol 1e-8 {d_tight}; range of the reference {span}")
    for k, tol in TOLERANCES["default"].items():
        assert d_default[k] < tol, (k, d_default[k], tol)
    for k, tol in TOLERANCES["tight"].items():
        assert d_tight[k] < tol, (k, d_tight[k], tol)
        assert d_tight[k] < d_default[k] / 20, (k, d_tight[k], d_default[k])
    # the comparison means something: the responses are large against the tolerances
    assert span["x_mm"] > 1.0 and span["theta_deg"] > 0.5 and span["p_psi"] > 10.0


@pytest.mark.parametrize("method", ["LSODA", "Radau"])
@pytest.mark.parametrize("case", list(CASES))
def test_matches_scipy(fast, case, method):
    check_against(fast, case, method)


@pytest.mark.parametrize("case", list(CASES))
def test_references_agree(fast, case):
    d = max_diffs(fast.reference(case, "LSODA"), fast.reference(case, "Radau"))
    print(f"{case}: LSODA vs Radau {d}")
    for k, tol in TOLERANCES["tight"].items():
        assert d[k] < tol / 5, (k, d[k])


@pytest.fixture(scope="module")
def long():
    return Comparison(T_SLOW)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["LSODA", "Radau"])
@pytest.mark.parametrize("case", list(CASES))
def test_matches_scipy_long(long, case, method):
    check_against(long, case, method)
