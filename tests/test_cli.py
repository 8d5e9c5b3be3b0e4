"""End-to-end tests of the ``ycable`` command line: real short simulation runs, no mocks.

Runs are 2 s of scenario4 (hover) so the whole file stays well under 30 s.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ground.config_file import CONFIG_DIR
from ground.log_rows import COLUMNS
from ycable import cli
from ycable.cli import sim as cli_sim
from ycable.cli import sweep
from ycable.outputs import run_folder as output

# every command's module now, at collection: the campaign's load pyarrow, which imports ssl, and the unit
# tier's socket guard (conftest.py) would refuse that inside a test
cli.all_subcommands()

DURATION_S = 2.0
LOG_HZ = 125.0  # scenario4's log rate
EXPECTED_ROWS = int(DURATION_S * LOG_HZ) + 1  # samples at t = 0, 1/125, ..., 2 s
ROW_TOLERANCE = 1
FIGURES = ("fig_trajectory.png", "fig_formation.png", "fig_swing.png", "fig_ude.png")
SCENARIO4 = CONFIG_DIR / "scenarios" / "scenario4.toml"
SUBPROCESS_TIMEOUT_S = 120


def _sim(*extra: str) -> list[str]:
    return ["sim", "scenario4", "--duration", str(DURATION_S), *extra]


def _broken_scenario(tmp_path: Path, old: str, new: str) -> Path:
    """scenario4 with one line edited, written to tmp_path."""
    text = SCENARIO4.read_text()
    assert old in text
    path = tmp_path / "broken.toml"
    path.write_text(text.replace(old, new, 1))
    return path


def _console_script() -> list[str]:
    """The installed ``ycable`` entry point next to the interpreter, else ``python -m ycable``."""
    script = Path(sys.executable).parent / "ycable"
    return [str(script)] if script.exists() else [sys.executable, "-m", "ycable"]


def test_sim_writes_run_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """sim writes the CSV (all columns, one row per log sample), summary.json and the four figures."""
    out = tmp_path / "run"
    assert cli.main(_sim("--out", str(out))) == 0
    stdout = capsys.readouterr().out
    for name in ("timeseries.csv", "summary.json", *FIGURES):
        assert (out / name).stat().st_size > 0, name
    with (out / "timeseries.csv").open() as fh:
        header = next(csv.reader(fh))
        rows = sum(1 for _ in fh)
    assert set(COLUMNS) <= set(header)
    assert {"t_s", "L_m", "L_d_m", "q1_fhat_y_m_s2", "q1_ftrue_y_m_s2", "payload_x_m"} <= set(header)
    assert abs(rows - EXPECTED_ROWS) <= ROW_TOLERANCE
    summary = json.loads((out / "summary.json").read_text())
    assert summary["out_dir"] == str(out)
    assert summary["scenario"] == "scenario4" and summary["ude"] is True
    assert summary["sim_time_s"] == pytest.approx(DURATION_S)
    # the human summary names the key figure, the folder and every figure file
    assert "formation size error" in stdout and str(out) in stdout
    assert all(f in stdout for f in FIGURES)


def test_run_folder_reads_back_and_replots(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """read_timeseries restores the run (columns, data, summary) and `plot` re-draws the figures from it."""
    out = tmp_path / "run"
    assert cli.main(_sim("--out", str(out), "--no-plots")) == 0
    assert not any((out / f).exists() for f in FIGURES)
    res = output.read_timeseries(out)
    assert res.columns == COLUMNS
    assert res.data.shape == (EXPECTED_ROWS, len(COLUMNS))
    assert np.allclose(res.col("t_s")[[0, -1]], [0.0, DURATION_S])
    assert res.summary["scenario"] == "scenario4"
    capsys.readouterr()
    assert cli.main(["plot", str(out), "--scenario", "scenario3"]) == 0  # scenario3 has walls to draw
    assert all((out / f).stat().st_size > 0 for f in FIGURES)


def test_json_prints_only_the_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--json: stdout is exactly one JSON document, equal to summary.json; the folder goes to stderr."""
    out = tmp_path / "run"
    assert cli.main(_sim("--out", str(out), "--json", "--no-plots", "--epsilon", "2")) == 0
    captured = capsys.readouterr()
    printed = json.loads(captured.out)  # fails on any extra text around the JSON
    assert printed == json.loads((out / "summary.json").read_text())
    assert printed["epsilon"] == 2.0
    assert str(out) in captured.err


def test_default_out_dir_is_new_and_labelled(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Without --out each run gets its own runs/<UTC stamp>-<scenario>-<label> folder, never reused."""
    monkeypatch.chdir(tmp_path)
    short = ["--duration", "0.2", "--no-plots", "--json"]
    assert cli.main(["sim", "scenario4", *short, "--no-ude"]) == 0
    assert cli.main(["sim", "scenario4", *short, "--no-ude"]) == 0
    assert cli.main(["sim", "scenario4", *short, "--epsilon", "0.5"]) == 0
    dirs = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert len(dirs) == 3
    assert sum("-scenario4-noude" in d for d in dirs) == 2
    assert sum(d.endswith("-scenario4-eps0.5") for d in dirs) == 1
    assert all((tmp_path / "runs" / d / "timeseries.csv").exists() for d in dirs)


def test_existing_nonempty_out_dir_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """An explicit --out holding files is not overwritten: exit 2, the old file untouched."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "timeseries.csv").write_text("keep me")
    assert cli.main(_sim("--out", str(out), "--no-plots")) == 2
    assert "error:" in capsys.readouterr().err
    assert (out / "timeseries.csv").read_text() == "keep me"


def test_unknown_scenario_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A bad scenario name: exit 2, one `error:` line naming it and the known scenarios, no traceback."""
    assert cli.main(["sim", "no_such_scenario", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "no_such_scenario" in err and "scenario4" in err
    assert "Traceback" not in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ("duration_s = 40.0", "duration_s = -5.0", "duration_s"),
        ("rate_hz = 125.0", "rate_hz = 125.0\nrate_hz_typo = 1", "log.rate_hz_typo"),
        ("formation_size_m = 1.0", "formation_size_m = [1.0", "invalid TOML"),
    ],
)
def test_broken_scenario_file_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], old: str, new: str, key: str
) -> None:
    """A broken scenario TOML: exit 2 with a message naming the file and the offending key."""
    path = _broken_scenario(tmp_path, old, new)
    assert cli.main(["sim", str(path), "--no-plots", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and str(path) in err and key in err
    assert "Traceback" not in err


def test_bad_arguments_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    """argparse errors come back as exit code 2 from main() instead of a SystemExit."""
    assert cli.main([]) == 2
    assert cli.main(["sim", "scenario4", "--duration", "-1"]) == 2
    assert cli.main(["sweep", "scenario4", "--epsilon", "1,0"]) == 2
    assert cli.main(["sweep", "scenario4", "--epsilon", "1,1"]) == 2
    assert "must be" in capsys.readouterr().err


def test_sweep_with_no_ude(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """sweep with two epsilons and --no-ude: a 3-row table, per-case timeseries, sweep.json and Figure 12."""
    out = tmp_path / "sweep"
    argv = ["sweep", "scenario4", "--epsilon", "0.5,2", "--no-ude", "--duration", str(DURATION_S), "--out", str(out)]
    assert cli.main(argv) == 0
    captured = capsys.readouterr()
    with (out / "sweep.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["case"] for r in rows] == ["eps0.5", "eps2", "noude"]
    assert [r["ude"] for r in rows] == ["True", "True", "False"]
    assert [r["epsilon"] for r in rows] == ["0.5", "2", ""]
    assert set(sweep.SWEEP_COLUMNS) == set(rows[0])
    err_max = [float(r["formation_size_error_max_m"]) for r in rows]
    assert err_max[0] < err_max[1] < err_max[2]  # Theorem 1 (ii) and Figure 12: smaller epsilon, smaller error
    for r in rows:
        assert (out / f"case-{r['case']}" / "timeseries.csv").exists()
    assert (out / "fig12_sweep.png").stat().st_size > 0
    report = json.loads((out / "sweep.json").read_text())
    assert [c["case"] for c in report["cases"]] == ["eps0.5", "eps2", "noude"]
    assert all(label in captured.out for label in ("eps0.5", "eps2", "noude"))
    assert "[1/3]" in captured.err and "[3/3]" in captured.err  # one progress line per case


def test_extra_subcommands_plug_in(capsys: pytest.CaptureFixture[str]) -> None:
    """build_parser takes register functions, so sitl/plant/flightstack can be added without touching main."""

    def register_hello(sub: object) -> None:
        p = sub.add_parser("hello")  # type: ignore[attr-defined]
        p.set_defaults(func=lambda args: 0)

    parser = cli.build_parser([*cli.all_subcommands(), register_hello])
    args = parser.parse_args(["hello"])
    assert args.func(args) == 0
    assert parser.parse_args(["sim", "scenario4"]).func is cli_sim.cmd_sim


def test_command_table_names_what_each_module_registers() -> None:
    """main imports only the module of the command it runs, so the table must name the right one."""
    for command in cli.COMMANDS:
        sub = argparse.ArgumentParser().add_subparsers()
        cli.register_function(command)(sub)
        assert command in sub.choices, f"{cli.COMMANDS[command]} does not register {command!r}"


@pytest.mark.processes
def test_a_sitl_child_loads_only_its_own_command(tmp_path: Path) -> None:
    """`ycable flightstack` / `ycable plant` (three per SITL run) start without Dask, matplotlib, the
    offboard controller or each other's module: start-up is part of every SITL run's wall time."""
    heavy = ["dask", "distributed", "matplotlib", "pyarrow", "ycable.offboard.main", "ycable.campaign.runner"]
    for command, other in (("flightstack", "ycable.harness.plant_main"), ("plant", "ycable.harness.flightstack_main")):
        code = (
            "import sys\nfrom ycable import cli\n"
            f"assert cli.main([{command!r}, '--help']) == 0\n"
            f"print([m for m in {[*heavy, other]!r} if m in sys.modules])"
        )
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
        assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout


@pytest.mark.processes
def test_console_script_subprocess(tmp_path: Path) -> None:
    """The installed entry point: --json gives parseable stdout; a config error exits 2 without a traceback."""
    ok = subprocess.run(
        [*_console_script(), *_sim("--json", "--no-plots", "--out", str(tmp_path / "run"))],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=SUBPROCESS_TIMEOUT_S,
        check=False,
    )
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["scenario"] == "scenario4"
    broken = _broken_scenario(tmp_path, "duration_s = 40.0", "duration_s = -5.0")
    bad = subprocess.run(
        [*_console_script(), "sim", str(broken)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=SUBPROCESS_TIMEOUT_S,
        check=False,
    )
    assert bad.returncode == 2
    assert bad.stdout == ""
    assert bad.stderr.startswith("error: ") and "duration_s" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "runs").exists()  # nothing written for a run that never started
