"""simulate under JAX transformations: vmap over parameter sets, no recompilation for new values, grad,
and failed solves reported per sample (not NaN, not an exception inside a batch).

Compilation dominates the cost here (each new structure of simulate compiles for tens of seconds), so
every test uses the same input structure and number of save times as tests/test_scipy.py, and the
batched tests the same batch size: the compiled code is shared within one pytest process.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fcsjax
from fcsjax import ActiveActive, Params, PlantInputs, Sine, SolverConfig, Step, Sum
from fcsjax.physics.params import as_arrays, replace
from fcsjax.solve.simulate import simulate_arrays

N_TS = 61
TS = np.linspace(0.0, 0.2, N_TS)
BETA = "fluid.bulk_modulus"
BIAS = "ehsv.null_bias"


def plant_inputs(step=0.0, amplitude=0.0, hinge=0.0, frequency=5.0, step_time=0.05, hinge_time=0.1):
    """The same structure as tests/test_scipy.py's (a current step plus a sine on both actuators, a
    hinge-moment step), so that simulate's compilation is shared."""
    current = Sum((Step(time=step_time, after=step), Sine(amplitude=amplitude, frequency=frequency, start=0.0)))
    return PlantInputs(current=(current, current), hinge_moment=Step(time=hinge_time, after=hinge))


INPUTS = plant_inputs(step=0.002)  # 2 mA step on both actuators at 50 ms


def with_values(beta=1.4e9, bias=0.0, base=None):
    """Params with the bulk modulus of both hydraulic systems and actuator 1's valve null bias set."""
    p = Params() if base is None else base
    for k in (1, 2):
        p = replace(p, f"actuator_{k}.{BETA}", beta)
    return replace(p, f"actuator_1.{BIAS}", bias)


SETS = [(1.4e9, 0.0), (1.0e9, 4e-6), (1.8e9, -6e-6), (1.2e9, 2e-6)]  # (bulk modulus Pa, null bias A)


def stack(ps):
    return jax.tree.map(lambda *x: jnp.stack(x), *[as_arrays(p) for p in ps])


def run_batch(batch):
    return jax.vmap(lambda p: fcsjax.simulate(p, INPUTS, TS))(batch)


@pytest.fixture(scope="module")
def singles():
    """One simulate per parameter set, in a Python loop."""
    out = []
    for beta, bias in SETS:
        tr = fcsjax.simulate(with_values(beta, bias), INPUTS, TS)
        tr.check()
        out.append(tr)
    return out


@pytest.fixture(scope="module")
def batched():
    """The same parameter sets, stacked and vmapped."""
    return run_batch(stack([with_values(b, n) for b, n in SETS]))


# Reference magnitudes (SI) of the outputs compared: the solver's atol (1e-6) acts on the state divided
# by these (half stroke, 0.5 rad, supply pressure; force: supply pressure x piston area).
SCALES = {"xp_1": 0.05, "xp_2": 0.05, "theta_s": 0.5, "p_a_1": 2.07e7, "force_fight": 5.2e4}


def assert_same_trajectory(a, b, what):
    """vmap and a loop run the same algorithm, but batched kernels round differently and the adaptive
    step-size control amplifies that into slightly different steps (up to 13 in ~600): they agree to
    well within the solver's tolerance (measured: <= 1e-7 of the scale), not bitwise."""
    for name, scale in SCALES.items():
        x, y = np.asarray(a.outputs[name]), np.asarray(b.outputs[name])
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-6 * scale, err_msg=f"{what}: {name}")
    # Measured with the lines in the plant (76 states): 595/595, 608/608 and 585/598 steps; a rounding
    # difference that flips one accept/reject decision moves the rest of the run's steps.
    assert abs(int(a.num_steps) - int(b.num_steps)) <= 0.05 * int(b.num_steps), what


def test_vmap_matches_loop(singles, batched):
    tr = batched
    assert tr.outputs["xp_1"].shape == (len(SETS), N_TS)
    assert np.all(np.asarray(tr.ok)) and np.all(np.asarray(tr.equilibrium_ok))
    worst = 0.0
    for k, single in enumerate(singles):
        sample = jax.tree.map(lambda x: x[k], tr)
        assert_same_trajectory(sample, single, f"sample {k}")
        worst = max(worst, max(float(np.max(np.abs(np.asarray(sample.outputs[n]) - np.asarray(single.outputs[n]))))
                               / s for n, s in SCALES.items()))
    print(f"vmap vs loop: max difference {worst:.1e} of the scale; steps {np.asarray(tr.num_steps)} vs "
          f"{[int(s.num_steps) for s in singles]}")
    # each sample of the batch stepped on its own (a batch in lockstep would give all the same count;
    # each sample's count is within 5 % of its own run's above). Not the same set of counts as the
    # loop's: a rounding flip moves one (2026-12-25, this machine: [589 600 592 597] against
    # [589, 597, 592, 597], at the commit CI had passed too).
    steps = np.asarray(tr.num_steps)
    assert len(set(steps.tolist())) > 1
    # the parameter sets really differ in their response
    xp = np.asarray(tr.outputs["xp_1"])
    assert np.min(np.ptp(xp, axis=0)[-10:]) > 1e-5  # > 10 um between the sets at the end


# --------------------------------------------------------------------------------------------------
# (2) new values, same structure: no recompilation
# --------------------------------------------------------------------------------------------------


class CompileCounter:
    """Counts XLA backend compilations while active (jax.monitoring events)."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.count = 0
        self.active = False

    def __call__(self, event, duration, **kwargs):
        if self.active and event == self.EVENT:
            self.count += 1

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self)
        self.active = True
        return self

    def __exit__(self, *exc):
        self.active = False
        unregister = getattr(jax.monitoring, "unregister_event_duration_listener", None)
        if unregister is not None:
            unregister(self)


def test_no_recompilation_for_new_values(singles):
    cache_size = getattr(getattr(simulate_arrays, "_cached", None), "_cache_size", None)
    before = cache_size() if cache_size else None
    variants = [
        (with_values(1.1e9, 4e-5, base=replace(Params(), "actuator_2.supply.pressure", 2.0e7)),
         plant_inputs(step=-0.001, amplitude=0.001, hinge=500.0, frequency=7.0, step_time=0.07, hinge_time=0.12),
         np.linspace(0.0, 0.15, N_TS)),
        (with_values(1.6e9, -1e-5, base=replace(Params(), "surface.inertia", 3.0)),
         plant_inputs(step=0.003, amplitude=0.0005, hinge=-800.0, frequency=3.0, step_time=0.02, hinge_time=0.03),
         np.linspace(0.0, 0.1, N_TS)),
    ]
    with CompileCounter() as counter:
        results = [fcsjax.simulate(p, u, ts) for p, u, ts in variants]
        jax.block_until_ready(results)
    assert counter.count == 0, f"{counter.count} compilations for new values of the same structure"
    if cache_size:
        assert cache_size() == before
    for tr in results:
        tr.check()
    # and the values did reach the compiled code
    assert not np.allclose(np.asarray(results[0].outputs["xp_1"]), np.asarray(results[1].outputs["xp_1"]))
    assert float(results[0].outputs["hinge_moment"][-1]) == 500.0
    assert float(results[1].outputs["hinge_moment"][-1]) == -800.0


# --------------------------------------------------------------------------------------------------
# (3) gradients
# --------------------------------------------------------------------------------------------------


def test_equilibrium_gradient_matches_finite_difference():
    """Implicit differentiation through the equilibrium's Newton solve (lax.custom_root): d x_p, d p_a w.r.t.
    actuator 1's null bias and supply pressure, against central differences. Cheap to compile, so it
    runs in a few seconds; the full trajectory gradient is below."""
    system = ActiveActive()
    inputs = as_arrays(PlantInputs())
    base = as_arrays(Params())

    def eq(theta):  # theta: null bias (uA), supply pressure (MPa) of actuator 1
        p = replace(base, "actuator_1.ehsv.null_bias", theta[0] * 1e-6)
        p = replace(p, "actuator_1.supply.pressure", theta[1] * 1e6)
        y, ok = fcsjax.equilibrium(system, p, inputs)
        a = y.actuators
        return jnp.stack([a.x_p[0] * 1e3, a.x_p[1] * 1e3, a.p_inlet[0] * 1e-6, a.p_a[0] * 1e-6]), ok

    theta = jnp.array([0.5, 20.0])
    f = jax.jit(eq)
    assert bool(f(theta)[1])
    jac = np.asarray(jax.jit(jax.jacrev(lambda t: eq(t)[0]))(theta))
    assert np.all(np.isfinite(jac))
    fd = np.stack([np.asarray(f(theta.at[i].add(h))[0] - f(theta.at[i].add(-h))[0]) / (2 * h)
                   for i, h in enumerate([1e-3, 1e-3])], axis=1)
    print(f"d(x_p1 mm, x_p2 mm, p_inlet1 MPa, p_a1 MPa)/d(bias uA, p_supply MPa):\nAD {jac}\nFD {fd}")
    # the null bias moves the surface (9.5 mm/mA: open-loop actuators find a far equilibrium) and the
    # supply pressure the inlet pressure (~1:1)
    assert abs(jac[0, 0]) > 1e-3 and jac[2, 1] > 0.5
    np.testing.assert_allclose(jac, fd, rtol=1e-4, atol=1e-6 * np.max(np.abs(fd)))


# The trajectory gradient. At the default tolerance a central difference of the loss is dominated by
# the adaptive stepping's noise for the bulk modulus (the loss hardly depends on it: d ln L / d ln beta
# ~ 1e-3, so a 1e-4 relative step moves L by ~1e-7 of itself, below the solver's 1e-6): a relative step of
# 1e-4 vs 1e-5 gives answers 15 % apart. At rtol 1e-8 the central differences at 1e-4 and 1e-5 agree to
# 6e-5 and match a central difference of scipy LSODA at rtol 1e-11 to 1e-5, so they are the reference:
# truncation O(h^2) ~ 1e-8, noise ~ 1e-8 L / (h dL/dtheta) ~ 1e-4. Asserted: 2e-3 relative.
GRAD_CONFIG = SolverConfig(rtol=1e-8, atol=1e-8)
GRAD_CASES = {"step": INPUTS, "sine+hinge": plant_inputs(amplitude=0.002, hinge=2000.0)}
FD_STEPS = (1.4e-4, 1e-3)  # 1e-4 relative on the bulk modulus (GPa); 1 nA on the null bias (uA), which is 0


def loss_of(theta, inputs):
    """Mean squared ram position (mm^2) of actuator 1 over TS; theta = (bulk modulus GPa, null bias uA),
    actuator 1's only."""
    p = replace(Params(), f"actuator_1.{BETA}", theta[0] * 1e9)
    p = replace(p, f"actuator_1.{BIAS}", theta[1] * 1e-6)
    tr = fcsjax.simulate(p, inputs, TS, config=GRAD_CONFIG)
    return jnp.mean((tr.outputs["xp_1"] * 1e3) ** 2)


_GRADIENTS: dict = {}


def gradients_of(case):
    """AD and central-difference gradients of the loss for one input case (one compilation of grad per
    input structure, kept for the module)."""
    if case not in _GRADIENTS:
        theta = jnp.array([1.4, 0.0])
        inputs = GRAD_CASES[case]
        ad = np.asarray(jax.jit(jax.grad(loss_of))(theta, inputs))
        loss = jax.jit(loss_of)
        fd = np.array([(float(loss(theta.at[i].add(h), inputs)) - float(loss(theta.at[i].add(-h), inputs))) / (2 * h)
                       for i, h in enumerate(FD_STEPS)])
        print(f"{case}: grad of mean xp_1^2 (mm^2) w.r.t. (bulk modulus GPa, null bias uA): AD {ad}, FD {fd}, "
              f"relative difference {ad / fd - 1}")
        _GRADIENTS[case] = ad, fd
    return _GRADIENTS[case]


# The step case runs by default (reverse mode through the stiff solver, both parameters); the sine
# with a hinge moment compiles its own gradient (another input structure): slow.
def test_trajectory_gradient_null_bias_step():
    ad, fd = gradients_of("step")
    assert np.all(np.isfinite(ad))
    np.testing.assert_allclose(ad[1], fd[1], rtol=2e-3)


def test_trajectory_gradient_bulk_modulus_step():
    ad, fd = gradients_of("step")
    np.testing.assert_allclose(ad[0], fd[0], rtol=2e-3)


@pytest.mark.slow
def test_trajectory_gradient_sine_hinge():
    ad, fd = gradients_of("sine+hinge")
    assert np.all(np.isfinite(ad))
    np.testing.assert_allclose(ad, fd, rtol=2e-3)


# --------------------------------------------------------------------------------------------------
# (4) failures are reported, not NaN
# --------------------------------------------------------------------------------------------------


def test_step_budget_exhausted_is_reported():
    tr = fcsjax.simulate(Params(), INPUTS, TS, config=SolverConfig(max_steps=5))
    assert not bool(tr.ok)
    assert int(tr.num_steps) == 5
    assert "maximum number of solver steps" in tr.message
    with pytest.raises(RuntimeError, match="the solver failed"):
        tr.check()
    # the save times the solve reached are filled, the ones after it are not finite (not silently NaN-free)
    xp = np.asarray(tr.outputs["xp_1"])
    assert np.isfinite(xp[0]) and not np.all(np.isfinite(xp))


def test_one_bad_sample_does_not_spoil_the_batch(singles, batched):
    # a negative bulk modulus makes the chambers a negative spring: the plant diverges exponentially
    # and the solver runs out of steps on that sample only (a bulk modulus of 1e3 Pa or a piston mass
    # of 1e-9 kg, by contrast, still solve: the first is slow, the second merely stiff)
    bad = with_values(-1.4e9, 0.0)
    sets = [with_values(*SETS[0]), with_values(*SETS[1]), bad, with_values(*SETS[3])]
    tr = run_batch(stack(sets))
    assert list(np.asarray(tr.ok)) == [True, True, False, True]
    assert "1 of 4" in tr.message
    with pytest.raises(RuntimeError):
        tr.check()
    assert int(tr.num_steps[2]) == SolverConfig().max_steps
    assert not np.all(np.isfinite(np.asarray(tr.outputs["xp_1"][2])))  # not to be used, and visibly so
    for k in (0, 1, 3):
        sample = jax.tree.map(lambda x: x[k], tr)
        # the same as in the batch without the bad sample (each sample's steps are its own) ...
        np.testing.assert_allclose(np.asarray(sample.outputs["xp_1"]), np.asarray(batched.outputs["xp_1"][k]),
                                   rtol=1e-12, atol=0)
        assert int(sample.num_steps) == int(batched.num_steps[k])
        # ... and as its single run
        assert_same_trajectory(sample, singles[k], f"sample {k}")


def test_a_tolerance_factor_given_as_an_array_is_the_loosened_tolerances():
    """SolverConfig.tolerance_factor as an array (what the fit's loosened iterations pass): the step-size
    controller gets rtol and atol times the factor, a factor of 1 is the default solve step for step,
    10 takes fewer steps, and one compiled program serves every factor (the fit's trace and compile
    happen once)."""
    from fcsjax.solve.simulate import step_controller

    c = step_controller(SolverConfig(rtol=2e-6, atol=3e-6, tolerance_factor=jnp.asarray(10.0)), INPUTS)
    assert float(c.rtol) == pytest.approx(2e-5, rel=1e-15) and float(c.atol) == pytest.approx(3e-5, rel=1e-15)
    params, inputs, ts = as_arrays(with_values()), as_arrays(INPUTS), jnp.asarray(TS)

    def run(config):
        return simulate_arrays(ActiveActive(), params, inputs, ts, None, config)

    default = run(SolverConfig())
    by_factor = run(SolverConfig(tolerance_factor=jnp.asarray(1.0)))
    with CompileCounter() as counter:
        loosened = run(SolverConfig(tolerance_factor=jnp.asarray(10.0)))
        jax.block_until_ready(loosened)
    assert counter.count == 0, f"{counter.count} compilations for another tolerance factor"
    assert int(by_factor.num_steps) == int(default.num_steps) > int(loosened.num_steps)
    np.testing.assert_allclose(by_factor.outputs["theta_s"], default.outputs["theta_s"], rtol=0, atol=1e-12)
    # Loosened, the solution moves by about the loosened tolerance, not more.
    err = np.max(np.abs(np.asarray(loosened.outputs["theta_s"]) - np.asarray(default.outputs["theta_s"])))
    assert 0 < err < 1e-4 * np.max(np.abs(np.asarray(default.outputs["theta_s"]))), err
