"""The README and docs/ stay true: the README's size and its two commands, every docs page linked, every
link resolving, every command they show accepted by the command line and run by a test, and the
README's Python example run as written.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from fcsjax import cli

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = sorted((ROOT / "docs").glob("*.md"))
DOCS = [README, *PAGES]
TESTS = ROOT / "tests"

# The test function (or fixture) that runs each documented command (a concrete one, with no
# placeholder) through the command line; a documented command is checked to be named in that
# function's own code, not merely somewhere in its file.
RUN_BY = {
    "paper": ("test_paper.py", "job"),  # `fcsjax paper --quick --out ...`, the module's fixture
    "fit": ("test_fit_example.py", "test_fit_of_the_example_recovers_the_truth"),  # the shipped example
    "montecarlo": ("test_montecarlo.py", "test_cli_writes_summary_table_and_plots"),  # fewer samples
    "fit-valve": ("test_valve_fit.py", "fitted"),  # synthetic curves, the module's fixture
    "simulate": ("test_cli.py", "default_run"),  # the built-in scenario, the module's fixture
    "scenario": ("test_docs.py", "test_the_cheap_documented_commands_run"),
    "fit-fleet": ("test_fleet_cli.py", "test_the_example_fleet_end_to_end"),  # the shipped fleet
    "design-test": ("test_design.py", "test_the_shipped_design_space_runs_end_to_end_shortened"),
    "allocate": ("test_allocation.py", "test_the_command_allocates_a_short_step_end_to_end"),  # a short step
    "track": ("test_track.py", "test_the_shipped_example_finds_the_air_and_follows_the_leak"),  # the shipped example
}

# The default-suite test (not marked slow) that runs each command of the README's example block, and
# the shipped input it runs it on ("" where the command takes none).
README_RUNS = {
    "paper": ("test_paper.py", "job", ""),
    "fit": ("test_fit_example.py", "test_fit_of_the_example_recovers_the_truth", "experiment.toml"),
    "fit-fleet": ("test_fleet_cli.py", "test_the_example_fleet_end_to_end", "fleet.toml"),
    "design-test": ("test_design.py", "_shortened_example_space", "design_space.toml"),
    "montecarlo": ("test_montecarlo.py", "test_cli_writes_summary_table_and_plots", ""),
    "allocate": ("test_allocation.py", "test_the_command_allocates_a_short_step_end_to_end", ""),
    "track": ("test_track.py", "test_the_shipped_example_finds_the_air_and_follows_the_leak", "track.toml"),
}


def code_lines(path: Path):
    """Every shell line of a page: 4-space indented blocks and ``` blocks that are not Python or TOML."""
    fence = None
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if line.startswith("```"):
            fence = None if fence is not None else (line[3:].strip() or "text")
            continue
        if fence in ("bash", "sh", "shell", "text") or (fence is None and line.startswith("    ")):
            text = line.strip()
            if text.startswith(("fcsjax ", ".venv/bin/fcsjax ", "python", ".venv/bin/python ")):
                yield n, text


def inline_commands(path: Path):
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        for m in re.finditer(r"`((?:\.venv/bin/)?(?:fcsjax|python) [^`]+)`", line):
            yield n, m.group(1)


def commands():
    out = []
    for path in DOCS:
        for n, text in [*code_lines(path), *inline_commands(path)]:
            for part in text.split("&&"):
                part = part.strip()
                if re.match(r"^(\.venv/bin/)?fcsjax ", part) or part.startswith(("python -m fcsjax ", "python benchmarks/",
                                                                                  ".venv/bin/python benchmarks/")):
                    out.append((f"{path.name}:{n}", part))
    return out


COMMANDS = commands()


def fcsjax_argv(text: str) -> list[str] | None:
    argv = shlex.split(text)
    if argv[0].endswith("fcsjax"):
        return argv[1:]
    if argv[:3] == ["python", "-m", "fcsjax"]:
        return argv[3:]
    return None


def test_readme_is_short_and_links_every_page():
    text = README.read_text()
    assert len(text.splitlines()) <= 80  # a front page: the rest lives in docs/
    for page in PAGES:
        assert f"](docs/{page.name})" in text, f"README does not link docs/{page.name}"


def _slug(heading: str) -> str:
    s = heading.strip().lower()
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.name)
def test_every_link_resolves(path):
    bad = []
    for m in re.finditer(r"\]\(([^)\s]+)\)", path.read_text()):
        target = m.group(1)
        if re.match(r"^[a-z]+://", target):
            continue
        file, _, anchor = target.partition("#")
        dest = (path.parent / file).resolve() if file else path
        if not dest.exists():
            bad.append(target)
            continue
        if anchor and dest.suffix == ".md":
            slugs = {_slug(h) for h in re.findall(r"^#+ (.+)$", dest.read_text(), re.M)}
            if anchor not in slugs:
                bad.append(target)
    assert not bad, f"{path.name}: broken links {bad}"


def test_the_two_setup_commands_and_ci():
    text = README.read_text()
    main_job = "python3 -m venv .venv && .venv/bin/pip install -e . && .venv/bin/fcsjax paper --out paper"
    # the bench extra (casadi) too, so that the peer benchmark's transcription test runs in CI
    tests = "python3 -m venv .venv && .venv/bin/pip install -q -e '.[test,bench]' && .venv/bin/python -m pytest -q"
    assert main_job in text and tests in text
    ci = (ROOT / ".ci" / "run").read_text()
    assert ".venv/bin/pip install -q -e '.[test,bench]' && .venv/bin/python -m pytest -q" in ci


@pytest.mark.parametrize("where, text", COMMANDS, ids=[w for w, _ in COMMANDS])
def test_every_documented_command_is_accepted_and_run_by_a_test(where, text):
    argv = fcsjax_argv(text)
    if argv is None:  # a benchmark or validation script: it must exist and take its options
        script = ROOT / shlex.split(text)[1]
        assert script.is_file(), f"{where}: {script} does not exist"
        r = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True, cwd=ROOT)
        assert r.returncode == 0, f"{where}: {text}: {r.stderr}"
        # the script's own options: the tokens of its command line (a quoted argument is one token,
        # whatever options a command line inside it names)
        for opt in [m.group(1) for t in shlex.split(text) if (m := re.fullmatch(r"(--[a-z][a-z-]*)(=.*)?", t))]:
            assert opt in r.stdout, f"{where}: {script.name} has no option {opt}"
        return
    names = {c.__name__.rsplit(".", 1)[1].replace("_", "-") for c in cli.COMMANDS}
    if argv == ["..."]:
        return  # "python -m fcsjax ..."
    assert argv and argv[0] in names, f"{where}: `{text}` names no command"
    if len(argv) == 1 and argv[0] != "scenario":
        return  # prose naming a command
    if any(tok in ("...", "|") or tok.startswith("[") for tok in argv):
        return  # a synopsis, not a command
    parser = cli.parser()
    try:
        parser.parse_args(argv)
    except SystemExit as e:
        pytest.fail(f"{where}: `{text}` is not accepted by the command line (exit {e.code})")
    command = argv[0]
    concrete = not any(re.fullmatch(r"[A-Z][A-Z_.0-9]*(\.toml|\.csv|\.png)?", a) for a in argv[1:])
    if concrete:
        for a in argv[1:]:
            if a.endswith((".toml", ".csv")):
                assert (ROOT / a).is_file(), f"{where}: {a} does not exist"
        file, name = RUN_BY[command]
        assert _runs(TESTS / file, name, command), f"{where}: {file}::{name} does not run `fcsjax {command}`"


def test_the_cheap_documented_commands_run(capsys):
    assert cli.main(["scenario"]) == 0
    assert "[simulation]" in capsys.readouterr().out
    assert cli.main(["montecarlo", "--print-default"]) == 0
    assert "[[tolerance]]" in capsys.readouterr().out


def python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), re.S)


@pytest.mark.parametrize("path", [README, ROOT / "docs" / "python.md"], ids=lambda p: p.name)
def test_the_python_examples_run_as_written(path, capsys):
    blocks = python_blocks(path)
    assert blocks
    for code in blocks:
        exec(compile(code, str(path), "exec"), {"__name__": "__docs__"})  # noqa: S102 - our own docs


def _function(path: Path, name: str):
    import ast

    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.FunctionDef) and node.name == name:
            return node
    return None


def _runs(path: Path, name: str, command: str) -> bool:
    """Whether the function or fixture ``name`` of ``path`` exists and its own code names ``command``
    as a string (its argv's first word)."""
    import ast

    node = _function(path, name)
    return node is not None and any(isinstance(n, ast.Constant) and n.value == command for n in ast.walk(node))


def _calls_a_runner(path: Path, name: str, command: str) -> bool:
    """Whether ``name`` (a helper such as the shortened design space) is called by a default-run
    function of the same file that runs ``command``."""
    import ast

    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.FunctionDef) and node.name != name and not _slow(node):
            called = any(isinstance(n, ast.Call) and getattr(n.func, "id", None) == name for n in ast.walk(node))
            if called and _runs(path, node.name, command):
                return True
    return False


def _slow(node) -> bool:
    import ast

    return any("slow" in ast.unparse(d) for d in node.decorator_list)


def test_every_readme_command_is_run_by_the_default_suite():
    """Each command of the README (its example block and its main job) is run, on its shipped input,
    by a test the default run includes: README_RUNS names it, and that test is not marked slow."""
    documented = {fcsjax_argv(t)[0] for w, t in COMMANDS if w.startswith("README.md") and fcsjax_argv(t)
                  and len(fcsjax_argv(t)) > 1 and not any(a.startswith("[") or a == "..." for a in fcsjax_argv(t))}
    assert documented <= set(README_RUNS), f"README commands with no default-suite runner: {documented - set(README_RUNS)}"
    for command, (file, name, shipped) in README_RUNS.items():
        node = _function(TESTS / file, name)
        assert node is not None, f"{file} has no {name}"
        assert not _slow(node), f"{file}::{name} (the README's `fcsjax {command}`) is marked slow"
        assert _runs(TESTS / file, name, command) or _calls_a_runner(TESTS / file, name, command), \
            f"{file}::{name} does not run `fcsjax {command}`"
        source = (TESTS / file).read_text()
        if shipped:
            import ast

            assert shipped in ast.unparse(node) or shipped in source, f"{file}::{name} does not use {shipped}"
    # the check can fail: a function that runs another command, or none, does not count
    assert not _runs(TESTS / "test_docs.py", "test_the_cheap_documented_commands_run", "fit")
    assert not _runs(TESTS / "test_docs.py", "no_such_function", "scenario")
    # the shortened design runs through a default test as well
    runner = _function(TESTS / "test_design.py", "test_the_shipped_design_space_runs_end_to_end_shortened")
    assert runner is not None and not _slow(runner)


def test_the_commands_benchmark_times_every_concrete_readme_command():
    """benchmarks/commands.py (time to answer, cold and warm) finds every command the README runs on a
    shipped input, each once, with its own output folder."""
    from benchmarks.commands import readme_commands

    found = readme_commands()
    assert {c[0] for c in found} == set(README_RUNS)
    assert len(found) == len({tuple(c) for c in found})
    assert all("--out" in c for c in found)


# Figures live in docs/benchmarks.md (its dated "Current figures" table and the history after it):
# a paragraph of another page that dates a figure or says it was measured, beside a number with a
# unit of time, links that page. docs/paper_model.md restates the paper (its numbers are the
# paper's).
FIGURE_PAGES = [p for p in PAGES if p.name not in ("benchmarks.md", "paper_model.md")]
_DATE = re.compile(r"\b20\d\d-\d\d-\d\d\b")
_MEASURED = re.compile(r"\b[Mm]easured\b")
_TIME = re.compile(r"(?<![\w.])\d+(?:\.\d+)?(?: ?(?:-|to) ?\d+(?:\.\d+)?)? ?(?:s|ms|us|min|minutes)\b")
# Paragraphs (by their opening words) that match the rule's words but quote no measurement of the
# machine: their times are the records' or the model's own, their figures the model's outputs,
# reproduced by the test or command they name.
NOT_MEASUREMENTS = {
    "identification.md": {
        "Measured (`python -m pytest tests/test_fit_cli.py --runslow -k mixed_records`":
            "a test's fit results; 0.2 s is the records' length",
        "When: a long open-loop record of a lightly damped resonance":
            "a test's fit results (tests/test_shooting.py); its times are the record's input steps and length",
    },
    "paper.md": {
        "`fcsjax paper --out paper` on the defaults":
            "the model's step figures and the issue's tolerances, checked by tests/test_paper.py",
        "- What the lines moved":
            "the model's step figures before and after the lines",
    },
}


def paragraphs(text: str):
    """(first line number, text) of each paragraph of a markdown page: blank lines, headings and list
    items (nested ones too) start a new one; fenced code is skipped."""
    out, current, fence = [], [], False
    for n, line in enumerate(text.splitlines(), start=1):
        if line.startswith("```"):
            fence = not fence
            continue
        if fence:
            continue
        starts = not line.strip() or line.startswith("#") or re.match(r"^\s*(?:[-*]|\d+\.) ", line)
        if starts and current:
            out.append(current)
            current = []
        if line.strip() and not line.startswith("#"):
            current.append((n, line))
    if current:
        out.append(current)
    return [(p[0][0], "\n".join(line for _, line in p)) for p in out]


def untraced_figures(text: str, exempt=()) -> list[tuple[int, str]]:
    """The paragraphs that date a figure (2026-12-24) or say "measured", hold a number with a unit of
    time (s, ms, us, min) and link no section of docs/benchmarks.md; ``exempt`` holds the openings of
    paragraphs whose times are no measurement."""
    bad = []
    for n, para in paragraphs(text):
        if not (_DATE.search(para) or _MEASURED.search(para)) or not _TIME.search(para):
            continue
        if "](benchmarks.md" in para or any(para.lstrip().startswith(e) for e in exempt):
            continue
        bad.append((n, para.splitlines()[0][:100]))
    return bad


def test_the_figure_checker_flags_an_unlinked_measurement():
    link = "[current figures](benchmarks.md#current-figures-2026-12-24)"
    page = ("Some prose with 1.5 s of record and no figure.\n\n"
            "Measured (this command, 2 cores): 43.9 s wall.\n\n"
            "- Run on 2026-12-19: 132 s,\n  10 iterations.\n\n"
            f"Measured today: 30.7 s ({link}).\n\n"
            "- a list item of 20 ms, the input's step\n"
            "- measured on 2026-12-20:\n  17.45 us per step\n\n"
            "Measured by the test: 0.2 s records.\n")
    assert [n for n, _ in untraced_figures(page)] == [3, 5, 11, 14]
    assert [n for n, _ in untraced_figures(page, exempt=("Measured by the test",))] == [3, 5, 11]
    assert untraced_figures(page.replace("2 cores)", f"2 cores, {link})")) == untraced_figures(page)[1:]
    assert not untraced_figures("Fenced:\n\n```text\nMeasured 2026-12-24: 3 s\n```\n")


@pytest.mark.parametrize("path", FIGURE_PAGES, ids=lambda p: p.name)
def test_every_dated_or_measured_figure_links_the_benchmarks_page(path):
    exempt = NOT_MEASUREMENTS.get(path.name, {})
    text = path.read_text()
    assert not untraced_figures(text, exempt), \
        f"{path.name}: dated or measured times with no link to docs/benchmarks.md: {untraced_figures(text, exempt)}"
    # an exemption names a paragraph that is there and that the rule would otherwise flag
    flagged = [line for _, line in untraced_figures(text)]
    for opening in exempt:
        assert any(line.lstrip().startswith(opening[:100]) for line in flagged), f"{path.name}: stale exemption {opening!r}"
