"""Malformed and hostile input files, fed to every command that reads one: each ends with exactly one
line ``fcsjax: error: ...`` naming the file, exit status 2, nothing written, and no compile (the whole
table runs in seconds). The same hostile contents go to every file argument: empty, binary noise,
not UTF-8, a folder, a missing file, TOML nested past the recursion limit, a number too large for
any float, the right keys with the wrong kinds of value, a CSV with a header only."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from fcsjax.cli import main

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "identification" / "example"

HOSTILE = {
    "empty": b"",
    "noise": bytes(range(256)) * 8,
    "latin-1": "# r\xe9sum\xe9\n[simulation]\n".encode("latin-1"),
    "deep": (b"a = " + b"[" * 2000 + b"]" * 2000 + b"\n"),
    "huge": b"[simulation]\nduration = \"1e999 s\"\n",
    "kinds": b"[simulation]\nduration = [1, 2]\nrig = 3\n[[experiment]]\nname = 4\n[[tolerance]]\npath = []\n",
    "unterminated": b"[simulation\nduration = \"1 s\n",
    "nul": b"\x00" * 64,
}
HOSTILE_CSV = {
    "header only": b"time [s],current_1 [mA]\n",
    "noise": bytes(range(256)) * 8,
    "text": b"not,a\nbench,record\n",
    "empty": b"",
}


def _commands(path: Path, out: Path) -> dict:
    """Each command with ``path`` as its input file."""
    return {
        "simulate": ["simulate", str(path), "--csv", str(out / "r.csv")],
        "paper": ["paper", "--parameters", str(path), "--out", str(out)],
        "fit": ["fit", str(path), "--out", str(out)],
        "fit-fleet": ["fit-fleet", str(path), "--out", str(out)],
        "design-test": ["design-test", str(path), "--out", str(out)],
        "montecarlo": ["montecarlo", str(path), "--n", "4", "--out", str(out)],
        "allocate": ["allocate", str(path), "--limit", "force_fight_peak_N p99 <= 15 kN", "--out", str(out)],
        "track": ["track", str(path), "--out", str(out)],
    }


def _one_line_and_nothing_written(capsys, argv, out: Path, rc: int):
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, (argv, rc, err)
    assert len(err) == 1 and err[0].startswith("fcsjax: error: "), (argv, err)
    assert "Traceback" not in err[0]
    assert not out.exists() or not any(out.iterdir()), (argv, sorted(p.name for p in out.iterdir()))
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")], "a temporary left behind"
    return err[0]


@pytest.mark.parametrize("command", list(_commands(Path("x"), Path("o"))))
@pytest.mark.parametrize("case", list(HOSTILE) + ["missing", "folder"])
def test_a_hostile_file_gets_one_line_and_exit_2(tmp_path, capsys, monkeypatch, command, case):
    if (command, case) == ("paper", "empty"):
        pytest.skip("an empty parameter file is a valid one: every parameter at its default")
    monkeypatch.setenv("FCSJAX_CACHE_DIR", "")
    path = tmp_path / "input.toml"
    if case == "folder":
        path.mkdir()
    elif case != "missing":
        path.write_bytes(HOSTILE[case])
    out = tmp_path / "out"
    out.mkdir()  # an empty folder: simulate writes its CSV into it, the others their outputs
    argv = _commands(path, out)[command]
    line = _one_line_and_nothing_written(capsys, argv, out, main(argv))
    assert "input.toml" in line, line  # the file is named


@pytest.mark.parametrize("case", HOSTILE_CSV)
def test_a_hostile_bench_record_gets_one_line_and_exit_2(tmp_path, capsys, monkeypatch, case):
    """The shipped example's experiment file with one of its records replaced."""
    monkeypatch.setenv("FCSJAX_CACHE_DIR", "")
    for f in EXAMPLE.iterdir():
        if f.suffix in (".csv", ".toml"):
            (tmp_path / f.name).write_bytes(f.read_bytes())
    (tmp_path / "sweep_2000psi.csv").write_bytes(HOSTILE_CSV[case])
    out = tmp_path / "out"
    argv = ["fit", str(tmp_path / "experiment.toml"), "--out", str(out)]
    line = _one_line_and_nothing_written(capsys, argv, out, main(argv))
    assert "sweep_2000psi.csv" in line, line


@pytest.mark.parametrize("case", HOSTILE_CSV)
def test_a_hostile_valve_curve_gets_one_line_and_exit_2(tmp_path, capsys, case):
    path = tmp_path / "flow.csv"
    path.write_bytes(HOSTILE_CSV[case])
    out = tmp_path / "out"
    argv = ["fit-valve", "--flow-gain", str(path), "--supply-psi", "3000", "--rated-current-ma", "10",
            "--out", str(out)]
    line = _one_line_and_nothing_written(capsys, argv, out, main(argv))
    assert "flow.csv" in line, line


HOSTILE_FR = {
    "no phase column": b"frequency [Hz],amplitude [dB]\n1,0\n2,0\n3,0\n4,0\n5,0\n",
    "unknown column": b"frequency [Hz],amplitude [dB],lag [deg]\n1,0,0\n2,0,0\n3,0,0\n4,0,0\n5,0,0\n",
    "non-monotone frequency": b"frequency [Hz],amplitude [dB],phase [deg]\n1,0,0\n2,0,0\n5,0,0\n4,0,0\n6,0,0\n",
    "non-finite": b"frequency [Hz],amplitude [dB],phase [deg]\n1,0,0\n2,inf,0\n3,0,0\n4,0,0\n5,0,0\n",
    "frequency <= 0": b"frequency [Hz],amplitude [dB],phase [deg]\n-1,0,0\n2,0,0\n3,0,0\n4,0,0\n5,0,0\n",
    "amplitude not in dB": b"frequency [Hz],amplitude [1],phase [deg]\n1,1,0\n2,1,0\n3,1,0\n4,1,0\n5,1,0\n",
}


@pytest.mark.parametrize("case", list(HOSTILE_CSV) + list(HOSTILE_FR))
def test_a_hostile_valve_frequency_response_gets_one_line_and_exit_2(tmp_path, capsys, case):
    path = tmp_path / "fr.csv"
    path.write_bytes(HOSTILE_CSV.get(case, HOSTILE_FR.get(case)))
    out = tmp_path / "out"
    argv = ["fit-valve", "--frequency-response", str(path), "--supply-psi", "3000", "--rated-current-ma", "10",
            "--out", str(out)]
    line = _one_line_and_nothing_written(capsys, argv, out, main(argv))
    assert "fr.csv" in line, line


def test_the_table_covers_every_command_that_reads_a_file():
    from fcsjax.cli import COMMANDS

    reading = {c.__name__.rsplit(".", 1)[1].replace("_", "-") for c in COMMANDS} - {"scenario"}
    assert reading == set(_commands(Path("x"), Path("o"))) | {"fit-valve"}
    assert os.sep not in "".join(HOSTILE)  # case names are plain


def test_a_quantity_in_another_unit_of_its_dimension_reads_alike(tmp_path):
    """Imperial and SI spellings of the same quantities read to the same SI values where the files
    and options take them: an allocation limit (lbf against kN), a design space's limits (psi, in and A
    against MPa, mm and mA), a tolerance file's widths (in against mm)."""
    import math

    from fcsjax.montecarlo import allocation
    from fcsjax.montecarlo.spec import loads
    from identification.design import load_space

    kn, lbf = (allocation.parse_limit(f"force_fight_peak_N p99 <= {v}") for v in ("15 kN", f"{15e3 / 4.4482216152605!r} lbf"))
    assert math.isclose(kn.value, lbf.value, rel_tol=1e-12)
    text = (EXAMPLE / "design_space.toml").read_text()
    imperial = text
    for si, other in (('current = "5 mA"', 'current = "0.005 A"'), ('stroke = "20 mm"', f'stroke = "{20 / 25.4!r} in"'),
                      ('pressure_min = "2 MPa"', f'pressure_min = "{2e6 / 6894.757293168361!r} psi"'),
                      ('pressure_max = "19 MPa"', 'pressure_max = "190 bar"')):
        assert imperial.count(si) == 1, si
        imperial = imperial.replace(si, other)
    spaces = []
    for name, body in (("si.toml", text), ("imperial.toml", imperial)):
        (tmp_path / name).write_text(body)
        spaces.append(load_space(tmp_path / name).limits)
    for key in ("current", "stroke", "pressure_min", "pressure_max"):
        assert math.isclose(getattr(spaces[0], key), getattr(spaces[1], key), rel_tol=1e-12), key
    tol = '[[tolerance]]\npath = "actuator_1.lvdt.offset"\ndistribution = "normal"\nsigma = "{}"\n'
    a, b = (loads(tol.format(w)).variables[0] for w in ("0.05 mm", f"{0.05 / 25.4!r} in"))
    assert math.isclose(a.spread, b.spread, rel_tol=1e-12) and a.spread == pytest.approx(5e-5)
