"""Tolerance allocation (fcsjax.montecarlo.allocation, ``fcsjax allocate``).

By default: the limit and the tolerance file's allocation keys with their refusals, the smooth
quantile against scipy's Harrell-Davis estimator and its gradient against differences, the
distribution-free interval's coverage, the reparameterised draws against the Monte Carlo's own, the
physical caps, the allocation itself on analytic figures (the exact common factor of a homogeneous
figure, the Lagrange optimum of a linear one, a held tolerance, a limit that cannot be met), the
allocated file read back, and the command's refusals (all before any compile). Slow: the closed-loop
figure's gradient against differences, and the command end to end on a short step.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib

import numpy as np
import pytest
from scipy import stats

from fcsjax.cli import main
from fcsjax.montecarlo import DEFAULT_TOLERANCES_TOML, ToleranceError, allocation as al, load_tolerances, loads, sample
from fcsjax.montecarlo.sampling import scores

THREE = """
[sampling]
method = "random"
seed = 7

[[tolerance]]
path = "actuator_1.lvdt.offset"
distribution = "normal"
sigma = "0.03 mm"
cost = 2.0

[[tolerance]]
path = "actuator_2.lvdt.offset"
distribution = "normal"
sigma = "0.05 mm"
width_max = "0.2 mm"

[[tolerance]]
path = "actuator_1.attachment.rigging_offset"
distribution = "normal"
sigma = "0.04 mm"
cost = 0.5
cost_fixed = 1.0
"""
GAINS = np.array([9e7, -9e7, 4e7])  # N/m: a linear force per metre of each offset


class Linear:
    """A linear figure of the offsets (its gradient exact): ``f = a . (x - x0)``."""

    def __init__(self, spec, a=GAINS, absolute=False):
        self.x0, self.a, self.absolute = spec.nominal_values(), np.asarray(a, float), absolute

    def values(self, x):
        f = (x - self.x0) @ self.a
        return (np.abs(f) if self.absolute else f), np.ones(len(x), bool)

    def jacobian(self, x):
        f, ok = self.values(x)
        g = np.tile(self.a, (len(x), 1))
        if self.absolute:
            g = g * np.sign((x - self.x0) @ self.a)[:, None]
        return f, g, ok


class Curved(Linear):
    """A nonlinear figure: ``|a . d| + 1e12 |d|^2``, d = x - x0 (gradient exact)."""

    def values(self, x):
        d = x - self.x0
        return np.abs(d @ self.a) + 1e12 * np.sum(d**2, axis=1), np.ones(len(x), bool)

    def jacobian(self, x):
        d = x - self.x0
        f, ok = self.values(x)
        return f, np.sign(d @ self.a)[:, None] * self.a + 2e12 * d, ok


def quiet(_line):
    pass


# --- the limit ---------------------------------------------------------------------------------


def test_limits_read_in_the_figures_unit():
    lim = al.parse_limit("force_fight_peak_N p99 <= 15 kN")
    assert (lim.figure, lim.percentile, lim.bound, lim.value, lim.unit) == ("force_fight_peak_N", 99.0, "<=", 15e3, "N")
    lim = al.parse_limit("  pressure_min_Pa p0.5>=300 psi ")
    assert lim.bound == ">=" and lim.percentile == 0.5 and lim.value == pytest.approx(300 * 6894.757, rel=1e-6)
    assert al.parse_limit("surface_error_peak_deg p95 <= 0.01 rad").value == pytest.approx(math.degrees(0.01))
    m = al.with_margin(al.parse_limit("force_fight_peak_N p99 <= 10 kN"), 0.03)
    assert m.target == pytest.approx(9700) and m.excess(9700) == pytest.approx(0) and m.excess_stated(9700) < 0
    low = al.with_margin(al.parse_limit("pressure_min_Pa p1 >= 1 MPa"), 0.1)
    assert low.target == pytest.approx(1.1e6) and low.excess(1.0e6) > 0 and low.excess_stated(1.0e6) == 0


@pytest.mark.parametrize("text, message", [
    ("force_fight_peak_N < 15 kN", "expected 'FIGURE pP <= VALUE'"),
    ("force_fight_peak p99 <= 15 kN", "unknown figure 'force_fight_peak'"),
    ("force_fight_peak_N p100 <= 15 kN", "strictly between 0 and 100"),
    ("force_fight_peak_N p0 <= 15 kN", "strictly between 0 and 100"),
    ("force_fight_peak_N p99 <= 15", "has no unit"),
    ("force_fight_peak_N p99 <= 15 MPa", "expected a force"),
    ("force_fight_peak_N p99 <= 0 kN", "a limit of zero"),
    ("force_fight_peak_N p99 <= -15 kN", "is a magnitude (never negative)"),
    ("surface_error_final_abs_deg p95 <= -1 deg", "is a magnitude"),
])
def test_bad_limits_are_refused_in_one_line(text, message):
    with pytest.raises(al.AllocationError) as e:
        al.parse_limit(text)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_a_negative_limit_on_a_signed_figure_is_kept():
    assert al.parse_limit("pressure_min_Pa p1 >= -50 kPa").value == pytest.approx(-5e4)


def test_sample_counts_no_machine_can_hold_are_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "out"
    for argv in (["--n", "1000000000000"], ["--n", "100", "--verify", "1000000000000"]):
        assert main(["allocate", "--limit", "force_fight_peak_N p99 <= 15 kN", *argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "would need about" in err[0] and "samples fit" in err[0], err
    assert not out.exists()


# --- the tolerance file's allocation keys --------------------------------------------------------


def test_the_allocation_keys_are_read_per_tolerance():
    spec = loads(THREE)
    t = spec.tolerances
    assert [x.path for x in t] == ["actuator_1.lvdt.offset", "actuator_2.lvdt.offset",
                                  "actuator_1.attachment.rigging_offset"]
    assert [x.cost for x in t] == [2.0, 1.0, 0.5] and [x.cost_fixed for x in t] == [0.0, 0.0, 1.0]
    assert t[1].ratio_max == pytest.approx(4.0) and t[0].ratio_max == 2.0 and t[0].ratio_min == 0.1
    assert (t[0].width, t[0].unit_written, t[0].key) == (0.03, "mm", "sigma")
    default = load_tolerances()
    held = [x.path for x in default.tolerances if not x.allocate]
    assert held == ["actuator.fluid.bulk_modulus"]
    assert [x.variables for x in default.tolerances][:2] == [(0, 1), (2, 3)]  # one tolerance, both actuators
    np.testing.assert_allclose(al.costs(spec, [0.5, 1.0, 2.0]), [4.0, 1.0, 1.25])


@pytest.mark.parametrize("line, message", [
    ('cost = 0', "must be positive"),
    ('cost = "cheap"', "cost"),
    ('cost_fixed = -1', "must be >= 0"),
    ('width_min = "0.04 mm"', "must hold the file's width"),
    ('width_max = "0.01 mm"', "must hold the file's width"),
    ('width_min = "1 s"', "width_min"),
    ('allocate = "no"', "expected true or false"),
    ('price = 3', "price"),
])
def test_bad_allocation_keys_are_refused_in_one_line(line, message):
    text = THREE.replace('sigma = "0.03 mm"\ncost = 2.0', f'sigma = "0.03 mm"\n{line}')
    with pytest.raises(ToleranceError) as e:
        loads(text, "tol.toml")
    s = str(e.value)
    assert s.startswith("tol.toml: tolerance[0]") and message in s and "\n" not in s


# --- quantiles -----------------------------------------------------------------------------------


@pytest.mark.parametrize("n, p", [(50, 0.5), (400, 0.95), (1000, 0.99), (37, 0.1)])
def test_the_smooth_quantile_is_harrell_davis(n, p):
    x = np.random.default_rng(n).standard_normal(n)
    q, w = al.smooth_quantile(x, p)
    assert q == pytest.approx(float(stats.mstats.hdquantiles(x, prob=[p])[0]), rel=1e-10)
    assert w.sum() == pytest.approx(1.0) and np.all(w >= 0)
    # its gradient with respect to the samples is the weights (no ties)
    i = int(np.argmax(w))
    h = 1e-7
    xp, xm = x.copy(), x.copy()
    xp[i] += h
    xm[i] -= h
    assert (al.smooth_quantile(xp, p)[0] - al.smooth_quantile(xm, p)[0]) / (2 * h) == pytest.approx(w[i], rel=1e-5)


def test_the_quantile_weights_concentrate_where_the_gradients_are_taken():
    w = np.sort(al.quantile_weights(1000, 0.99))[::-1]
    k = int(np.searchsorted(np.cumsum(w), al.WEIGHT_MASS)) + 1
    assert 15 <= k <= 40  # the samples differentiated for p99 of 1000


def test_the_interval_covers_the_true_quantile_at_least_95_percent_of_the_time():
    rng = np.random.default_rng(3)
    true = stats.norm.ppf(0.99)
    hits = 0
    trials = 400
    for _ in range(trials):
        lo, hi = al.quantile_interval(rng.standard_normal(1000), 0.99)
        hits += lo <= true <= hi
    assert hits / trials >= 0.93  # 95 % up to the binomial's discreteness and 400 trials' scatter


# --- the reparameterised draws ---------------------------------------------------------------------


def test_the_draws_at_unit_ratios_are_the_monte_carlos_own():
    spec = load_tolerances()
    z = scores(spec, 64)
    np.testing.assert_allclose(al.sample_values(spec, z, np.ones(len(spec.tolerances))), sample(spec, 64),
                               rtol=1e-12, atol=0)


def test_a_scaled_draw_and_its_derivative():
    spec = loads(DEFAULT_TOLERANCES_TOML.replace('distribution = "truncnormal"\nmode = "percent"\nsigma = "10 %"\n'
                                                 'truncate = 3', 'distribution = "lognormal"\nsigma = "10 %"'))
    z = scores(spec, 16)
    for j, v in enumerate(spec.variables):
        h = 1e-6
        fd = (v.scaled(z[:, j], 0.7 + h) - v.scaled(z[:, j], 0.7 - h)) / (2 * h)
        np.testing.assert_allclose(v.d_scaled(z[:, j], 0.7), fd, rtol=1e-6, atol=1e-12 * abs(v.nominal) + 1e-300)
    assert any(v.distribution == "lognormal" for v in spec.variables)


def test_the_physical_caps_keep_every_draw_within_its_bounds():
    spec = load_tolerances()
    z = scores(spec, 500)
    cap = al.physical_caps(spec, z)
    leak = [t.path for t in spec.tolerances].index("actuator.cylinder.internal_leak_area")
    assert cap[leak] == pytest.approx(0.99 * 2.0)  # uniform +-50 %: at 2x the area reaches zero
    from fcsjax.physics import params as pt

    x = al.sample_values(spec, z, np.minimum(cap, 10.0))
    for j, v in enumerate(spec.variables):
        meta = pt.field_meta(spec.nominal, v.targets[0])
        if meta.get("lo") is not None:
            assert np.all(x[:, j] > meta["lo"])


# --- the allocation on analytic figures ----------------------------------------------------------


def test_the_common_factor_of_a_homogeneous_figure_is_exact():
    spec = loads(THREE)
    lim = al.parse_limit("force_fight_initial_abs_N p99 <= 5 kN")
    a = al.allocate(spec, lim, n=4000, figure=Linear(spec), progress=quiet)
    # a linear figure of zero-mean offsets is homogeneous in the widths: Q(c r) = c Q(r)
    assert a.common_factor == pytest.approx(5e3 / a.before.quantile, rel=2 * al.FEASIBLE)
    assert abs(lim.excess(a.after.quantile)) <= al.FEASIBLE
    assert a.after.cost < a.common.cost
    assert np.all(a.after.ratios >= a.bounds[:, 0] * (1 - 1e-9)) and np.all(a.after.ratios <= a.bounds[:, 1] * (1 + 1e-9))


def test_the_allocation_of_a_linear_figure_is_the_lagrange_optimum():
    """For f = a . d with independent normal d_j of sd r_j s_j, Q_p = z_p sqrt(sum (a_j s_j r_j)^2);
    minimising sum b_j / r_j under Q_p = L gives r_j proportional to (b_j / (a_j s_j)^2)^(1/3). On the
    samples, the allocation must cost no more than that direction scaled to meet the limit, and lie
    within a few per cent of it (the cost is flat at its optimum: with 20,000 samples the sampling
    error alone moved a ratio 8 %, with 200,000 under 2 %)."""
    spec = loads(THREE)
    spec = dataclasses.replace(spec, tolerances=tuple(dataclasses.replace(t, cost_fixed=0.0, ratio_max=10.0)
                                                      for t in spec.tolerances))
    fig = Linear(spec)
    lim = al.parse_limit("force_fight_initial_abs_N p99 <= 5 kN")
    a = al.allocate(spec, lim, n=200000, figure=fig, ftol=1e-9, progress=quiet)
    sd = np.array([v.sd for v in spec.variables])
    b = np.array([t.cost for t in spec.tolerances])
    direction = (b / (GAINS * sd) ** 2) ** (1 / 3)
    z = scores(spec, 200000)
    q = al.evaluate(spec, z, direction, fig, lim).quantile
    lagrange = direction * 5e3 / q  # homogeneous: scaled onto the limit exactly
    assert a.after.cost <= al.costs(spec, lagrange).sum() * (1 + 2e-3)
    np.testing.assert_allclose(a.after.ratios, lagrange, rtol=0.03)


def test_the_gradient_of_the_quantile_matches_differences():
    spec = loads(THREE)
    fig = Curved(spec)
    lim = al.parse_limit("force_fight_peak_N p95 <= 5 kN")
    z = scores(spec, 3000)
    r = np.array([0.8, 1.3, 0.6])
    e = al.evaluate(spec, z, r, fig, lim)
    for t in range(3):
        h = np.zeros(3)
        h[t] = 1e-5
        fd = (al.evaluate(spec, z, r + h, fig, lim).quantile - al.evaluate(spec, z, r - h, fig, lim).quantile) / 2e-5
        assert e.gradient[t] == pytest.approx(fd, rel=1e-4)
    assert e.mass >= al.WEIGHT_MASS and e.differentiated < 3000 // 10


def test_a_held_tolerance_keeps_its_width_and_a_limit_it_alone_breaks_is_refused():
    text = THREE.replace('sigma = "0.05 mm"\nwidth_max = "0.2 mm"', 'sigma = "0.05 mm"\nallocate = false')
    spec = loads(text)
    fig = Linear(spec, absolute=True)
    a = al.allocate(spec, "force_fight_initial_abs_N p99 <= 15 kN", n=2000, figure=fig, progress=quiet)
    assert a.after.ratios[1] == 1.0 and a.common.ratios[1] == 1.0
    # the held LVDT offset alone (0.05 mm sd x 9e7 N/m) puts p99 near 11.6 kN
    with pytest.raises(al.AllocationError, match="cannot be met"):
        al.allocate(spec, "force_fight_initial_abs_N p99 <= 8 kN", n=2000, figure=fig, progress=quiet)


class Counted:
    """A figure that counts its forward runs (rows per call)."""

    def __init__(self, figure):
        self.figure, self.calls = figure, []

    def values(self, x):
        self.calls.append(len(x))
        return self.figure.values(x)

    def jacobian(self, x):
        return self.figure.jacobian(x)


class Offset(Linear):
    """:class:`Linear` plus a constant: the nominal design alone gives ``c``."""

    def __init__(self, spec, c):
        super().__init__(spec, absolute=True)
        self.c = c

    def values(self, x):
        f, ok = super().values(x)
        return f + self.c, ok  # Linear.jacobian takes f from here and the gradient stays a's


@pytest.mark.parametrize("held", [False, True])
def test_a_limit_past_the_zero_width_figure_is_refused_before_the_search(held):
    """A limit that the figure at zero width (the nominal design; with the held tolerances at theirs)
    already breaks: refused after the first evaluation and one forward run at zero width (of one
    sample where every tolerance is allocatable), naming the figure there, not searched."""
    text = THREE.replace('sigma = "0.05 mm"\nwidth_max = "0.2 mm"', 'sigma = "0.05 mm"\nallocate = false') if held else THREE
    spec = loads(text)
    fig = Counted(Offset(spec, 10e3))
    # held: the LVDT offset alone (0.05 mm sd x 9e7 N/m) adds about 11.6 kN at p99 to the 10 kN nominal
    with pytest.raises(al.AllocationError, match=r"cannot be met: with every allocatable tolerance at zero width"
                       r" \(the nominal design.*\), force_fight_initial_abs_N p99 is (10|2\d\.\d+) kN"):
        al.allocate(spec, "force_fight_initial_abs_N p99 <= 9 kN", n=2000, figure=fig, progress=quiet)
    assert fig.calls == [2000, 2000 if held else 1]
    # within reach of the nominal (10 kN): searched, and met
    fig = Counted(Offset(spec, 10e3))
    a = al.allocate(spec, "force_fight_initial_abs_N p99 <= 25 kN", n=2000, figure=fig, progress=quiet)
    assert abs(al.parse_limit("force_fight_initial_abs_N p99 <= 25 kN").excess(a.after.quantile)) <= al.FEASIBLE


def test_the_search_stops_at_its_budget_with_the_best_ratios_found():
    spec = loads(THREE)
    a = al.allocate(spec, "force_fight_initial_abs_N p99 <= 5 kN", n=2000, figure=Linear(spec, absolute=True),
                    max_evaluations=2, progress=quiet)
    assert "stopped after 2 evaluations" in a.message
    assert a.after.cost <= a.common.cost and abs(al.parse_limit("force_fight_initial_abs_N p99 <= 5 kN")
                                                  .excess(a.after.quantile)) <= al.FEASIBLE


# --- the allocated file --------------------------------------------------------------------------


def test_the_allocated_file_reads_back_with_the_widths_scaled(tmp_path):
    (tmp_path / "p.toml").write_text("[actuator_1.lvdt]\noffset = \"0.01 mm\"\n")
    src = tmp_path / "tol.toml"
    src.write_text('parameters = "p.toml"\n' + THREE + '\n[scenario.step]\nduration = "0.5 s"\n')
    spec = load_tolerances(src)
    text = al.allocated_toml(spec, [0.5, 2.0, 1.0], "made by a test\nsecond line")
    assert text.startswith("# made by a test\n# second line\n")
    back = loads(text, "allocated.toml")
    assert [v.spread for v in back.variables] == pytest.approx([0.5 * 3e-5, 2 * 5e-5, 4e-5])
    assert [t.cost for t in back.tolerances] == [2.0, 1.0, 0.5]
    assert back.scenario("step").duration == 0.5 and back.seed == spec.seed
    assert back.nominal_values()[0] == pytest.approx(1e-5)  # the parameter file, by its absolute path
    default = load_tolerances()
    same = loads(al.allocated_toml(default, np.ones(len(default.tolerances))))
    assert same.variables == default.variables and np.array_equal(same.correlation, default.correlation)
    assert tomllib.loads(text)["tolerance"][0]["sigma"] == "0.015 mm"


# --- the command's refusals (before any compile) -------------------------------------------------


@pytest.mark.parametrize("args, message", [
    (["--limit", "force_fight_peak_N p99 < 15 kN"], "expected 'FIGURE pP <= VALUE'"),
    (["--limit", "ff p99 <= 15 kN"], "unknown figure 'ff'"),
    (["--n", "5"], "--n 5: at least 10 samples"),
    (["--verify", "3"], "--verify 3"),
    (["--margin", "60"], "--margin 60"),
    (["--max-evaluations", "0"], "--max-evaluations 0"),
    (["--verify-seed", "20261213"], "other than the file's"),
    (["TOL"], "no such file"),
    (["HELD"], "nothing to allocate"),
    (["BAD"], "tolerance[0] (actuator.lvdt.offset).cost"),
])
def test_the_command_refuses_bad_input_in_one_line_and_writes_nothing(tmp_path, capsys, args, message):
    held = tmp_path / "held.toml"
    held.write_text('[[tolerance]]\npath = "actuator.lvdt.offset"\ndistribution = "normal"\nsigma = "0.03 mm"\n'
                    "allocate = false\n")
    bad = tmp_path / "bad.toml"
    bad.write_text('[[tolerance]]\npath = "actuator.lvdt.offset"\ndistribution = "normal"\nsigma = "0.03 mm"\n'
                   "cost = -1\n")
    files = {"TOL": str(tmp_path / "missing.toml"), "HELD": str(held), "BAD": str(bad)}
    args = [files.get(a, a) for a in args]
    if "--limit" not in args:
        args += ["--limit", "force_fight_peak_N p99 <= 15 kN"]
    out = tmp_path / "out"
    assert main(["allocate", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fcsjax: error:") and message in err and "\n" not in err
    assert not out.exists()


# --- slow: the closed loop -------------------------------------------------------------------------

SHORT = """
[sampling]
method = "lhs"
seed = 11

[[tolerance]]
path = "actuator.lvdt.offset"
distribution = "truncnormal"
sigma = "0.033 mm"
truncate = 3
cost = 2

[[tolerance]]
path = "actuator.ehsv.null_bias"
distribution = "truncnormal"
sigma = "0.033 mA"
truncate = 3

[[tolerance]]
path = "actuator.attachment.rigging_offset"
distribution = "uniform"
half_width = "0.1 mm"

[scenario.step]
duration = "0.3 s"
"""


@pytest.mark.slow
def test_the_closed_loop_figure_gradient_matches_differences_through_the_monte_carlo(tmp_path):
    """dQ/dr, and each sample's d figure / dr, from the figure's forward-mode Jacobian through the
    closed loop against central differences of the Monte Carlo's own forward runs. The converters'
    quantisers pass the gradient straight through (fcsjax.physics.fcc.quantise): with 16-bit words a
    reading one LSB off moves the peak by ~2e-3, so the differences are taken with 32-bit words, where
    the figure is smooth to the solver's tolerance. A step of 5e-3 in the ratio: measured, the quantile's
    gradient agreed to 1e-6 and every sample's within 1.7 %; at 2e-2 samples swap ranks and peaks move
    between instants inside the step (the quantile's difference then 3.7 % off on the LVDT offset)."""
    words = "".join(f"[actuator_{k}.controller]\nadc_bits = 32\ndac_bits = 32\n" for k in (1, 2))
    (tmp_path / "p.toml").write_text(words)
    (tmp_path / "tol.toml").write_text('parameters = "p.toml"\n' + SHORT)
    spec = load_tolerances(tmp_path / "tol.toml")
    fig = al.ClosedLoopFigure(spec, "step", "force_fight_peak_N")
    lim = al.parse_limit("force_fight_peak_N p90 <= 6 kN")
    z = scores(spec, 32)
    r = np.array([0.7, 1.2, 0.5])
    e = al.evaluate(spec, z, r, fig, lim)  # also checks the two programs agree on the figure to 1e-4
    assert e.failed == 0
    x = al.sample_values(spec, z, r)
    f, g, ok = fig.jacobian(x)
    assert ok.all()
    h = 5e-3
    for t in range(3):
        d = np.zeros(3)
        d[t] = h
        fp, fm = fig.values(al.sample_values(spec, z, r + d))[0], fig.values(al.sample_values(spec, z, r - d))[0]
        dx = np.zeros_like(x)
        for j in spec.tolerances[t].variables:
            dx[:, j] = spec.variables[j].d_scaled(z[:, j], r[t])
        per_sample = np.sum(g * dx, axis=1)
        fd = (fp - fm) / (2 * h)
        np.testing.assert_allclose(per_sample, fd, rtol=3e-2, atol=1e-3 * np.max(np.abs(f)), err_msg=f"tolerance {t}")
        qd = (al.evaluate(spec, z, r + d, fig, lim).quantile - al.evaluate(spec, z, r - d, fig, lim).quantile) / (2 * h)
        assert e.gradient[t] == pytest.approx(qd, rel=1e-3, abs=1e-3 * abs(e.quantile)), t


def test_the_command_allocates_a_short_step_end_to_end(tmp_path, capsys):
    tol = tmp_path / "short.toml"
    tol.write_text(SHORT)
    out = tmp_path / "out"
    rc = main(["allocate", str(tol), "--limit", "force_fight_peak_N p90 <= 6 kN", "--n", "48", "--verify", "48",
               "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    doc = json.loads((out / "allocation.json").read_text())
    assert sorted(p.name for p in out.iterdir()) == ["allocated.toml", "allocation.json", "allocation.png"]
    assert doc["before"]["value"] > 6e3 and abs(doc["predicted"]["value"] / 6e3 - 1) <= al.FEASIBLE
    assert doc["cost_after"] <= doc["cost_common_factor"]
    assert [t["path"] for t in doc["tolerances"]] == ["actuator.lvdt.offset", "actuator.ehsv.null_bias",
                                                     "actuator.attachment.rigging_offset"]
    for key in ("value", "ci95", "n", "seed"):
        assert key in doc["verified"]
    back = load_tolerances(out / "allocated.toml")
    ratios = [t["ratio"] for t in doc["tolerances"]]
    assert [v.spread for v in back.variables][::2] == pytest.approx(
        [3.3e-5 * ratios[0], 3.3e-5 * ratios[1], 1e-4 * ratios[2]], rel=1e-5)
