"""fcsjax fit-valve: recovery of known parameters from synthetic curves (noise, up/down hysteresis), the
derived figures against numpy on the same curves, the outputs, and one-line errors for bad input."""

import dataclasses
import json

import numpy as np
import pytest

from fcsjax import cli
from fcsjax.files import parameters as params
from fcsjax.physics.params import Ehsv, Fluid
from identification import valve as vf

PSI, LPM, MA = vf.PSI, vf.LPM, vf.MA
COND = vf.Conditions(supply=3000 * PSI, rated_current=0.02, flow_gain_dp=1000 * PSI, tare=0.5 * LPM)
HYST = 0.6e-3
KT = COND.rated_opening / COND.rated_current * 0.02 * 4000.0
TRUE = dataclasses.replace(Ehsv(), rated_current=0.02, torque_constant=KT, area_gradient=0.012, lap=5e-6,
                           radial_clearance=4e-6, pilot_leak_area=3e-8, null_bias=0.4e-3)
ARGS = ["--supply-psi", "3000", "--flow-gain-dp-psi", "1000", "--rated-current-ma", "20", "--tare-leakage-lpm", "0.5"]


def _write(tmp_path, curves, gpm_header=False):
    files = {}
    if gpm_header:  # a flow meter of the opposite sign, on both no-load flow tests
        c = curves[vf.FLOW_VS_DP]
        curves = dict(curves)
        curves[vf.FLOW_VS_DP] = dataclasses.replace(c, y=-c.y)
    for k, c in curves.items():
        path = tmp_path / f"{k}.csv"
        vf.write_curve_csv(path, c)
        files[k] = path
    if gpm_header:  # the real bench's header form: current_A, flow_gpm
        c = curves[vf.FLOW_GAIN]
        with open(files[vf.FLOW_GAIN], "w") as f:
            f.write("current_A,flow_gpm\n")
            f.writelines(f"{float(a)!r},{float(b) / (3.785411784e-3 / 60)!r}\n" for a, b in zip(c.x, -c.y))  # opposite polarity
    return files


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("valve")
    curves = vf.synthetic_curves(TRUE, Fluid(), COND, n=300, noise=0.003, hysteresis=HYST, seed=3)
    files = _write(tmp, curves, gpm_header=True)
    out = tmp / "out"
    argv = ["fit-valve", "--flow-gain", str(files[vf.FLOW_GAIN]), "--pressure-gain", str(files[vf.PRESSURE_GAIN]),
            "--leakage", str(files[vf.LEAKAGE]), "--flow-vs-dp", str(files[vf.FLOW_VS_DP]), *ARGS, "--out", str(out)]
    assert cli.main(argv) == 0
    return curves, out, json.loads((out / "valve_fit.json").read_text())


def test_parameters_recovered_within_3_percent(fitted):
    _, _, r = fitted
    p = r["parameters"]
    for name in ("area_gradient", "lap", "radial_clearance", "pilot_leak_area", "null_bias"):
        assert p[name]["estimate"] == pytest.approx(getattr(TRUE, name), rel=0.03), name
        assert p[name]["unit"] and p[name]["std_error"] > 0
    for k in ("flow_gain", "pressure_gain", "internal_leakage"):
        assert p[f"hysteresis_{k}"]["estimate"] == pytest.approx(HYST, rel=0.05), k
        assert r["hysteresis"][k]["measured_ma"] == pytest.approx(HYST / MA, rel=0.2)
    assert r["polarity"] == dict(flow_gain=-1.0, pressure_gain=1.0, internal_leakage=1.0, flow_vs_pressure_drop=-1.0)
    assert r["converged"]


def test_figures_match_numpy_on_the_synthetic_curves(fitted):
    curves, _, r = fitted
    fg, lk = curves[vf.FLOW_GAIN], curves[vf.LEAKAGE]
    i0 = -TRUE.null_bias
    up = np.arange(fg.n) < fg.n // 2
    m = np.abs(fg.x - i0) <= 0.5 * COND.rated_current
    assert r["flow_gain_lpm_per_ma"] == pytest.approx(abs(np.polyfit(fg.x[m], fg.y[m], 1)[0]) * MA / LPM, rel=0.01)
    ends = [np.abs(fg.y[np.abs(np.abs(fg.x) - COND.rated_current) < 1e-9]).mean()]
    assert r["rated_flow_lpm"] == pytest.approx(ends[0] / LPM, rel=0.01)
    # the pressure-gain transition spans ~0.5 mA: 300 points over +-20 mA give it two points, so the numpy
    # figure is taken on a denser record of the same synthetic valve (same noise, same hysteresis)
    both = vf.synthetic_curves(TRUE, Fluid(), COND, n=40000, noise=0.003, hysteresis=HYST, seed=4,
                               kinds=(vf.PRESSURE_GAIN, vf.LEAKAGE))
    dense, lk = both[vf.PRESSURE_GAIN], both[vf.LEAKAGE]
    gains, peaks = [], []
    for sweep in (up, ~up):
        half = np.arange(dense.n) < dense.n // 2
        x, y = dense.x[half if sweep[0] else ~half], dense.y[half if sweep[0] else ~half]
        band = np.abs(y) <= 0.4 * COND.supply
        gains.append(abs(np.polyfit(x[band], y[band], 1)[0]))
        y = lk.y[half if sweep[0] else ~half]
        peaks.append(np.convolve(y, np.ones(41) / 41, mode="valid").max() - COND.tare)
    assert r["pressure_gain_bar_per_ma"] == pytest.approx(np.mean(gains) * MA / 1e5, rel=0.03)
    assert r["null_leakage_lpm"] == pytest.approx(np.mean(peaks) / LPM, rel=0.03)


def test_outputs_and_parameter_file(fitted):
    _, out, r = fitted
    for key in ("flow_gain_lpm_per_ma", "rated_flow_lpm", "null_leakage_lpm", "pressure_gain_bar_per_ma",
                "parameters", "rms"):
        assert key in r
    assert set(r["rms"]) == {"flow_gain", "pressure_gain", "internal_leakage", "flow_vs_pressure_drop"}
    assert r["rms_units"]["flow_gain"] == "gpm" and r["rms_units"]["pressure_gain"] == "psi"
    assert r["rms"]["pressure_gain"] < 0.01 * 6000  # noise 0.3 % of the range
    for k in r["rms"]:
        assert (out / f"{k}_model.csv").is_file() and (out / f"{k}.png").stat().st_size > 1000
    p = params.load(out / "valve_parameters.toml")
    for a in (p.actuator_1, p.actuator_2):
        assert a.ehsv.area_gradient == pytest.approx(r["parameters"]["area_gradient"]["estimate"])
        assert a.ehsv.rated_current == pytest.approx(0.02)
        assert a.ehsv.torque_constant == pytest.approx(KT)
    assert not [f for f in out.parent.iterdir() if f.name.endswith(".tmp")]


def _bad(tmp_path, capsys, argv):
    out = tmp_path / "out"
    rc = cli.main(["fit-valve", *argv, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("fcsjax: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    assert not out.exists()
    return err


def _csv(tmp_path, text, name="c.csv"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


GOOD = "current [mA],flow [L/min]\n" + "".join(f"{i},{-0.5 * i}\n" for i in np.linspace(-20, 20, 40))


@pytest.mark.parametrize("case, text, extra, message", [
    ("missing column", "current [mA],pressure [psi]\n1,2\n", [], "no flow column"),
    ("wrong unit", GOOD.replace("flow [L/min]", "flow [psi]"), [], "pressure"),
    ("no unit", GOOD.replace("flow [L/min]", "flow"), [], "has no unit"),
    ("unknown unit", GOOD.replace("[mA]", "[mAh]"), [], "unknown unit"),
    ("too few points", "current_mA,flow_lpm\n1,2\n2,3\n", [], "at least 20"),
    ("nan", GOOD.replace("-0.5,", "nan,", 1).replace("\n-20.0,", "\nnan,", 1), [], "not a finite number"),
    ("rated current zero", GOOD, ["--rated-current-ma", "0"], "rated current must be positive"),
    ("dp above supply", GOOD, ["--flow-gain-dp-psi", "3500"], "exceeds the supply"),
    ("flat curve", "current [mA],flow [L/min]\n" + "".join(f"{i},1\n" for i in range(30)), [], "does not follow"),
])
def test_bad_input_one_line_error_exit_2_no_output(tmp_path, capsys, case, text, extra, message):
    path = _csv(tmp_path, text)
    argv = ["--flow-gain", path, *ARGS, *extra]
    err = _bad(tmp_path, capsys, argv)
    assert message in err, err


def test_no_curve_and_missing_file(tmp_path, capsys):
    assert "no curve given" in _bad(tmp_path, capsys, ARGS)
    assert "no such file" in _bad(tmp_path, capsys, ["--leakage", str(tmp_path / "nope.csv"), *ARGS])


# --------------------------------------------------------------------------------------------------
# A byte order mark (Excel's) before the header; curves from one side of null; absent curves
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("header", ["current [mA],flow [L/min]", "current_mA,flow_lpm"])
def test_a_byte_order_mark_reads_like_the_same_curve_without_it(tmp_path, header):
    text = header + "\n" + GOOD.split("\n", 1)[1]
    plain, marked = tmp_path / "plain.csv", tmp_path / "excel.csv"
    plain.write_bytes(text.encode())
    marked.write_bytes(b"\xef\xbb\xbf" + text.encode())
    a, b = vf.read_curve(plain, vf.FLOW_GAIN), vf.read_curve(marked, vf.FLOW_GAIN)
    np.testing.assert_array_equal(b.x, a.x)
    np.testing.assert_array_equal(b.y, a.y)
    assert (b.x_column, b.y_column, b.x_unit, b.y_unit) == (a.x_column, a.y_column, a.x_unit, a.y_unit)
    assert a.x_column == header.split(",")[0] and a.n == 40


def _one_side(curve, below=None, above=None):
    m = np.ones(curve.n, bool)
    if below is not None:
        m &= curve.x < below
    if above is not None:
        m &= curve.x > above
    return dataclasses.replace(curve, x=curve.x[m], y=curve.y[m])


@pytest.fixture(scope="module")
def small_curves():
    return vf.synthetic_curves(TRUE, Fluid(), COND, n=200, noise=0.003, hysteresis=HYST, seed=5)


def _fit_cli(tmp_path, capsys, curves):
    files = _write(tmp_path, curves)
    opts = {vf.FLOW_GAIN: "--flow-gain", vf.PRESSURE_GAIN: "--pressure-gain", vf.LEAKAGE: "--leakage",
            vf.FLOW_VS_DP: "--flow-vs-dp"}
    out = tmp_path / "out"
    argv = ["fit-valve", *[a for k, p in files.items() for a in (opts[k], str(p))], *ARGS, "--out", str(out)]
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "Traceback" not in err and "error" not in err
    return err, json.loads((out / "valve_fit.json").read_text())


def test_absent_pressure_curve_gives_no_pressure_gain(tmp_path, capsys, small_curves):
    """A full flow-gain curve alone: its two figures and the null, nothing from the other tests."""
    err, r = _fit_cli(tmp_path, capsys, {vf.FLOW_GAIN: small_curves[vf.FLOW_GAIN]})
    assert "warning" not in err
    assert r["pressure_gain_bar_per_ma"] is None and r["figure_std_errors"]["pressure_gain_bar_per_ma"] is None
    assert "no pressure-gain curve given (--pressure-gain)" in r["not_determined"]["pressure_gain_bar_per_ma"]
    assert r["null_leakage_lpm"] is None and "--leakage" in r["not_determined"]["null_leakage_lpm"]
    assert set(r["not_determined"]) == {"pressure_gain_bar_per_ma", "null_leakage_lpm"}
    assert r["flow_gain_lpm_per_ma"] > 0 and r["rated_flow_lpm"] > 0 and r["warnings"] == []
    assert r["null_current_ma"] == pytest.approx(-TRUE.null_bias / MA, abs=0.05)
    assert {"lap", "null_bias"} <= set(r["parameters"]) and "radial_clearance" not in r["parameters"]


def test_one_sided_flow_curve_warns_and_reports_only_its_side(tmp_path, capsys, small_curves):
    """Negative currents only (null at -0.4 mA): the gain of that side is measured, the null is not."""
    fg = _one_side(small_curves[vf.FLOW_GAIN], below=-2e-3)
    assert vf.flow_one_sided(fg) and not vf.flow_one_sided(small_curves[vf.FLOW_GAIN])
    err, r = _fit_cli(tmp_path, capsys, {vf.FLOW_GAIN: fg})
    warnings = [line for line in err.splitlines() if line.startswith("fcsjax: warning: ")]
    assert len(warnings) == 1, err
    assert "the flow-gain curve lies on one side of null (currents -20 mA to -2" in warnings[0]
    assert "not determined: the other side's gain and rated flow" in warnings[0]
    assert "the null current" in warnings[0] and "lap is held at 0 um" in warnings[0]
    assert r["warnings"] == [warnings[0].removeprefix("fcsjax: warning: ")]
    assert r["curves"]["flow_gain"]["one_sided"] is True
    # the null is not reported: one side sees only null_bias + lap / Ks (the lap is not fitted)
    assert r["null_current_ma"] is None and r["null_current_measured_ma"] is None
    assert "one side of null" in r["not_determined"]["null_current_ma"]
    assert "lap" not in r["parameters"] and r["fixed_parameters"]["lap"]["value"] == 0.0
    ks = COND.rated_opening / COND.rated_current
    b_eff = TRUE.null_bias + TRUE.lap / ks  # 0.8 mA, where null_bias alone is 0.4 mA
    assert r["parameters"]["null_bias"]["estimate"] == pytest.approx(b_eff, abs=0.1e-3)
    # the measured side's gain is the figure; the absent curves' figures are null
    m = (fg.x < -3e-3) & (fg.x > -0.5 * COND.rated_current)
    slope = abs(np.polyfit(fg.x[m], fg.y[m], 1)[0]) * MA / LPM
    assert r["flow_gain_lpm_per_ma"] == pytest.approx(slope, rel=0.02)
    assert r["pressure_gain_bar_per_ma"] is None and r["null_leakage_lpm"] is None
    assert r["figures_depend_on_unfitted"] == {"flow_gain_lpm_per_ma": ["lap"]}


@pytest.mark.parametrize("kind, side, message", [
    (vf.PRESSURE_GAIN, dict(below=-2e-3), "the pressure-gain curve does not pass through null: its load pressure goes "
                                          "from -30"),
    (vf.PRESSURE_GAIN, dict(above=0.0), "-40 % to +40 % of the supply (-1200 to 1200 psi); a curve from one side"),
    (vf.LEAKAGE, dict(above=2e-3), "the internal-leakage curve shows no null peak: its leakage stays flat"),
    (vf.LEAKAGE, dict(below=-0.6e-3), "its leakage rises to its highest current over currents -20 mA to -0.6"),
])
def test_one_sided_pressure_or_leakage_curve_is_refused(tmp_path, capsys, small_curves, kind, side, message):
    """Their figures are read at null (the +-40 % slope, the null peak): one side of null cannot give them."""
    curves = {vf.FLOW_GAIN: small_curves[vf.FLOW_GAIN], kind: _one_side(small_curves[kind], **side)}
    files = _write(tmp_path, curves)
    opt = "--pressure-gain" if kind == vf.PRESSURE_GAIN else "--leakage"
    err = _bad(tmp_path, capsys, ["--flow-gain", str(files[vf.FLOW_GAIN]), opt, str(files[kind]), *ARGS])
    assert message in err, err
    assert str(files[kind]) in err
