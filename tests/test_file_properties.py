"""Issue 10 point 6, as a property: any mutation of the shipped lab file (its loopback copy: the
same document with the endpoints on 127.0.0.1) or of a shipped scenario, fed to the real
commands, ends in exit 0 with a sane result or in exit 2 with a message naming a field, never
a traceback or a hang. Bounded: a few dozen examples.

Each command is the `covfleet` entry point itself (services.cli.main, what the installed script
and `python -m services.cli` call) run in this process with its own stdout and stderr
(tests/cli_helpers.py), not a new interpreter per example: a fresh interpreter's imports were
nearly all of an example's time, and they are not what is tested (tests/test_file_bounds.py runs
check and simulate as processes, on the bounds these mutations probe)."""
from __future__ import annotations

import json
import math
import re
import subprocess
import tempfile
import tomllib
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.lab.labfile import dumps_toml
from tests.cli_helpers import covfleet_in_process

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = sorted((ROOT / "scenarios").glob("*.json"))
TIMEOUT = 60  # s per command: "no hang"


def loopback_copy_of_the_shipped_lab() -> dict:
    """deploy/lab.toml with every endpoint on loopback and the files it names dropped."""
    doc = tomllib.loads((ROOT / "deploy" / "lab.toml").read_text())
    doc["network"]["connect"] = ["tcp/127.0.0.1:1"]
    doc["network"]["router_listen"] = ["tcp/127.0.0.1:1"]
    doc["tracker"].pop("camera", None)
    doc["recorder"]["directory"] = "runs"
    return doc


LAB = loopback_copy_of_the_shipped_lab()
SECTIONS = set(LAB) | {"region", "robots", "tracker", "planner", "bridge", "network", "sim", "recorder", "name"}


def leaves(node, path=()):
    """Every (path, value) of a document, containers included (a path is a tuple of keys/indices)."""
    yield path, node
    if isinstance(node, dict):
        for k, v in node.items():
            yield from leaves(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from leaves(v, path + (i,))


NASTY = st.sampled_from([0, -1, 1, 2, 10, 60, 86400, 10**12, 10**20, 2**63, -(2**63) - 1, 1e-9, 1e-300, 1e9,
                         1e200, 1e300, -1e300, 1e308, 0.5, 3.5, "0.2", "", "é", "x" * 300, True, False,
                         [], [0, 0], [[0, 0], [1e-6, 0], [0, 1e-6]], {}, {"kind": "ellipse", "a": 0.3, "b": 0.1}])


@st.composite
def mutation(draw, doc: dict):
    """(mutated copy, path of the change): replace a value, delete a key or duplicate a list entry."""
    doc = json.loads(json.dumps(doc))
    paths = [p for p, _ in leaves(doc) if p]
    path = draw(st.sampled_from(paths))
    *parent_path, last = path
    parent = doc
    for k in parent_path:
        parent = parent[k]
    op = draw(st.sampled_from(["replace", "replace", "replace", "delete", "duplicate", "scale"]))
    if op == "delete":
        del parent[last]
    elif op == "duplicate" and isinstance(parent, list):
        parent.append(json.loads(json.dumps(parent[last])))
    elif op == "scale" and isinstance(parent[last], (int, float)) and not isinstance(parent[last], bool):
        parent[last] = parent[last] * draw(st.sampled_from([-1, 1e-7, 1e3, 1e300]))
    else:
        parent[last] = draw(NASTY)
    return doc, path


def run(*args: str) -> subprocess.CompletedProcess:
    return covfleet_in_process(*args, timeout=TIMEOUT)


def assert_clean_refusal(res: subprocess.CompletedProcess, source: Path, fields: set[str]) -> None:
    """Exit 2, no traceback, and the message starts with the file and then a field of it."""
    err = res.stderr
    assert res.returncode == 2, (res.returncode, err[-3000:])
    assert "Traceback" not in err, err[-3000:]
    after = err.split(f"{source}: ", 1)
    assert len(after) == 2, err  # names the file
    m = re.match(r"[\[(]?([A-Za-z_]+)", after[1])
    assert m and m.group(1) in fields, err  # then a field of it


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=mutation(LAB))
def test_mutated_lab_files_load_cleanly_or_are_refused_naming_a_field(case):
    doc, _path = case
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "lab.toml"
        try:
            path.write_text(dumps_toml(doc))
        except (TypeError, ValueError):
            return  # not expressible in TOML (e.g. an empty table list): no file to test
        res = run("check", "--config", str(path))
        if res.returncode == 0:
            summary = json.loads(res.stdout)
            assert 1 <= len(summary["robots"]) <= 256
            assert 0 < summary["region_area_m2"] < 1e9 and math.isfinite(summary["region_diameter_m"])
            assert all(e.startswith("tcp/127.0.0.1:") for e in summary["endpoints"])
        else:
            assert_clean_refusal(res, path, SECTIONS)


SCENARIO_DOCS = {p.name: json.loads(p.read_text()) for p in SCENARIOS}
SCENARIO_FIELDS = {"description", "region", "scheme", "agents", "density", "dt", "steps", "tolerance",
                   "id", "position", "heading", "sensing_radius", "uncertainty", "pattern", "gain",
                   "rotation_gain", "a", "b", "offset", "radius", "vertices", "kind", "base", "bumps",
                   "mean", "sigma", "weight"}


@st.composite
def scenario_mutation(draw):
    name = draw(st.sampled_from(sorted(SCENARIO_DOCS)))
    doc, path = draw(mutation(SCENARIO_DOCS[name]))
    return name, doc, path


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=scenario_mutation())
def test_mutated_scenarios_evaluate_and_simulate_cleanly_or_are_refused_naming_a_field(case):
    _name, doc, _path = case
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scenario.json"
        path.write_text(json.dumps(doc))
        res = run("evaluate", str(path), "--json")
        if res.returncode != 0:
            assert_clean_refusal(res, path, SCENARIO_FIELDS)
            return
        ev = json.loads(res.stdout)
        assert all(math.isfinite(ev[k]) and ev[k] >= 0 for k in ("H", "Hr", "Ha"))
        assert len(ev["agents"]) == len(doc["agents"])
        out = Path(tmp) / "out"
        sim = run("simulate", str(path), "--out", str(out), "--steps", "3", "--no-figure")
        assert sim.returncode == 0 and "Traceback" not in sim.stderr, sim.stderr[-3000:]
        assert (out / "run.mcap").exists() and not (out / "run.mcap.part").exists()
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["steps"] <= 3 and math.isfinite(metrics["final"]["Ha"])
