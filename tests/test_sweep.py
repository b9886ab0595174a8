"""`covfleet sweep`: the sweep file, parallel runs, the table, resuming after an interruption."""
from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.errors import CovfleetError
from common.files.sweep import SweepError, load_sweep, parse_sweep
from services.cli import main
from services.coverage.sweep import TABLE, read_table, run_one, run_sweep

ROOT = Path(__file__).resolve().parents[1]
STUDY2 = ROOT / "scenarios" / "study2_awgv.json"


def write(tmp_path: Path, body: str, name: str = "sweep.toml") -> Path:
    path = tmp_path / name
    path.write_text(f'scenario = "{STUDY2}"\n' + body, encoding="utf-8")
    return path


def test_grid_expands_lists_and_ranges_and_applies_them_to_every_agent(tmp_path):
    sweep = load_sweep(write(tmp_path, "steps = 3\n[vary]\nsensing_radius = [0.15, 0.17]\n"
                                       "uncertainty = {start = 0.0, stop = 0.02, num = 3}\n"
                                       "gain = {start = 0.5, stop = 1.5, step = 0.5}\n"))
    assert sweep.varied == ("sensing_radius", "uncertainty", "gain")
    assert len(sweep.runs) == 2 * 3 * 3
    assert len({r.key for r in sweep.runs}) == len(sweep.runs)
    run = next(r for r in sweep.runs if r.params == {"sensing_radius": 0.17, "uncertainty": 0.01, "gain": 1.5})
    assert run.scenario.steps == 3
    for agent in run.scenario.agents:
        assert (agent.sensing_radius, agent.uncertainty, agent.gain) == (0.17, 0.01, 1.5)
    assert sorted({r.params["gain"] for r in sweep.runs}) == [0.5, 1.0, 1.5]


def test_seeds_give_the_same_start_positions_each_time_inside_the_region(tmp_path):
    path = write(tmp_path, "[vary]\nseed = {start = 3, stop = 6}\nscheme = [\"power\", \"awgv\"]\n")
    a, b = load_sweep(path), load_sweep(path)
    assert [r.params["seed"] for r in a.runs if r.params["scheme"] == "awgv"] == [3, 4, 5]
    for ra, rb in zip(a.runs, b.runs):
        assert [x.position for x in ra.scenario.agents] == [x.position for x in rb.scenario.agents]
    region, agents, _ = a.runs[0].scenario.build()
    assert all(region.contains(x.position) for x in agents)
    starts = {tuple(x.position for x in r.scenario.agents) for r in a.runs}
    assert len(starts) == 3  # one start per seed, shared by both schemes
    base = tuple(tuple(x.position) for x in a.base.agents)
    assert base not in starts


@pytest.mark.parametrize("body, names", [
    ("[vary]\nuncertainty = [0.01, 0.5]\n", "vary.uncertainty = 0.5"),
    ("[vary]\nradius = [0.1]\n", "vary.radius"),
    ("[vary]\n", "nothing to vary"),
    ("[vary]\nsensing_radius = {start = 0.1, stop = 0.2}\n", "vary.sensing_radius"),
    ("[vary]\nseed = {start = 5, stop = 2}\n", "vary.seed"),
    ("[vary]\ngain = [1.0, 1.0]\n", "listed twice"),
    ("steps = -1\n[vary]\ngain = [1.0]\n", "steps = -1"),
    ("[vary]\nscheme = [\"voronoi\"]\n", "vary.scheme[0] = 'voronoi'"),
    ("[vary\n", "not valid TOML"),
])
def test_a_bad_sweep_file_is_refused_naming_the_field(tmp_path, body, names):
    path = write(tmp_path, body)
    with pytest.raises(SweepError) as err:
        load_sweep(path)
    assert isinstance(err.value, CovfleetError)
    assert names in str(err.value) and str(path) in str(err.value)


def test_a_missing_base_scenario_is_named(tmp_path):
    with pytest.raises(SweepError, match="scenario = 'nowhere.json'"):
        parse_sweep({"scenario": "nowhere.json", "vary": {"gain": [1.0]}}, source="s.toml", base_dir=tmp_path)


def test_cli_refuses_a_bad_file_with_exit_2(tmp_path, capsys):
    path = write(tmp_path, "[vary]\nuncertainty = [0.3]\n")
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "covfleet sweep:" in err and "vary.uncertainty = 0.3" in err and "uncertainty" in err
    assert not (tmp_path / "out" / TABLE).exists()


def test_parallel_runs_match_one_at_a_time_and_fill_the_table(tmp_path):
    sweep = load_sweep(write(tmp_path, "steps = 4\n[vary]\nuncertainty = [0.0, 0.02]\nseed = [1, 2]\n"))
    serial = run_sweep(sweep, tmp_path / "one", jobs=1, progress=False)
    parallel = run_sweep(sweep, tmp_path / "two", jobs=2, progress=False)
    assert serial["ran"] == parallel["ran"] == 4 and parallel["skipped"] == 0
    one = {r["run"]: r for r in read_table(tmp_path / "one" / TABLE)}
    two = {r["run"]: r for r in read_table(tmp_path / "two" / TABLE)}
    assert one.keys() == two.keys() == {r.key for r in sweep.runs}
    for key in one:
        for col in ("uncertainty", "seed", "steps", "converged", "H", "Hr", "Ha"):
            assert one[key][col] == two[key][col], (key, col)
    # the row is the run: same final H_a as simulating that scenario directly
    direct = run_one(sweep.runs[0])
    assert float(one[sweep.runs[0].key]["Ha"]) == direct["Ha"]
    assert 0 < direct["Ha"] <= 100 and direct["steps"] == 4


def test_resume_skips_finished_rows_and_drops_a_torn_line(tmp_path):
    sweep = load_sweep(write(tmp_path, "steps = 3\n[vary]\ngain = [0.5, 1.0, 2.0]\n"))
    full = run_sweep(sweep, tmp_path / "full", jobs=1, progress=False)
    assert full["ran"] == 3
    lines = (tmp_path / "full" / TABLE).read_text().splitlines(keepends=True)
    part = tmp_path / "part"
    part.mkdir()
    (part / TABLE).write_text("".join(lines[:2]) + lines[2][:10], encoding="utf-8")  # killed mid-row
    again = run_sweep(sweep, part, jobs=1, progress=False)
    assert again == {**again, "skipped": 1, "ran": 2}
    rows = read_table(part / TABLE)
    assert sorted(r["run"] for r in rows) == sorted(r.key for r in sweep.runs)
    assert {r["run"]: r["Ha"] for r in rows} == {r["run"]: r["Ha"] for r in read_table(tmp_path / "full" / TABLE)}
    assert run_sweep(sweep, part, jobs=2, progress=False)["ran"] == 0  # nothing left


def test_a_table_of_another_sweep_is_not_mixed_in(tmp_path):
    out = tmp_path / "out"
    run_sweep(load_sweep(write(tmp_path, "steps = 1\n[vary]\ngain = [1.0]\n", "a.toml")), out, progress=False)
    other = load_sweep(write(tmp_path, "steps = 1\n[vary]\nseed = [1]\n", "b.toml"))
    with pytest.raises(CovfleetError, match="not this sweep's"):
        run_sweep(other, out, progress=False)


def test_interrupted_command_resumes_where_it_stopped(tmp_path):
    """A real interruption: SIGINT to `covfleet sweep` after its first row, then the same command."""
    path = write(tmp_path, "steps = 200\ntolerance = 0.0\n[vary]\nseed = {start = 0, stop = 6}\n")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "services.cli", "sweep", str(path), "--out", str(out), "--jobs", "2"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    table = out / TABLE
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if table.exists() and len(table.read_text().splitlines()) >= 2:
            break
        time.sleep(0.05)
    finished_early = proc.poll() is not None
    if not finished_early:
        proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    before = read_table(table)
    # on a loaded machine the other rows and the exit can beat the signal (seen in a full run:
    # status 0); that is a finished run, judged as one below
    finished_early = finished_early or (proc.returncode == 0 and len(before) == 6)
    assert finished_early or proc.returncode == 130  # Ctrl-C: the CLI's interrupted status, no traceback
    assert 1 <= len(before) <= 6
    done = subprocess.run(cmd + ["--no-figure"], cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    assert f"({len(before)} already in" in done.stdout
    rows = read_table(table)
    assert sorted(r["seed"] for r in rows) == [str(s) for s in range(6)]
    with open(table, newline="") as f:
        assert all(len(r) == 8 for r in csv.reader(f))  # run, seed and the 6 results: no torn line
    assert not finished_early or len(before) == 6


def test_cli_writes_table_and_figure(tmp_path, capsys):
    path = write(tmp_path, "steps = 2\n[vary]\nsensing_radius = [0.15, 0.18]\nscheme = [\"power\", \"awgv\"]\n")
    assert main(["sweep", str(path), "--out", str(tmp_path / "o"), "--jobs", "1"]) == 0
    assert "4 runs (0 already in" in capsys.readouterr().out
    assert (tmp_path / "o" / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = read_table(tmp_path / "o" / TABLE)
    assert {(r["sensing_radius"], r["scheme"]) for r in rows} == {(a, b) for a in ("0.15", "0.18")
                                                                   for b in ("power", "awgv")}
    # power ignores the uncertainty, so its guaranteed disks are bigger: a different H_a
    assert len({r["Ha"] for r in rows}) == 4
    assert os.path.getsize(tmp_path / "o" / TABLE) > 0
