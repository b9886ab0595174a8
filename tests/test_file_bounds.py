"""Issue 10 point 6: every bad lab or scenario file the issue lists is refused by the real
commands with exit 2 and a message naming the field and the value: no traceback, no hang,
no half-written output. Lab files are the loopback lab's (127.0.0.1 only), mutated."""
from __future__ import annotations

import copy
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from services.lab.labfile import dumps_toml, write_sim_lab
from tests.cli_helpers import covfleet_in_process

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


def covfleet(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """The command as a process, as an operator or systemd starts it."""
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def covfleet_main(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """The same main() in this process (tests/cli_helpers.py): for the many cases below, whose
    fresh interpreters' imports were nearly all of this module's time; the cases that run
    `covfleet` as a process (the good lab, the lab without region, tracker detect, simulate's
    output) show that the process ends as main() does."""
    return covfleet_in_process(*args, timeout=timeout)


@pytest.fixture(scope="module")
def loopback_doc(tmp_path_factory) -> dict:
    path, lab = write_sim_lab(tmp_path_factory.mktemp("lab"))
    assert all(e.startswith("tcp/127.0.0.1:") for e in lab.network.connect + lab.network.router_listen)
    doc = tomllib.loads(path.read_text())
    doc["tracker"]["camera"] = str(path.parent / doc["tracker"]["camera"])  # the copies live elsewhere
    return doc


def write_doc(tmp_path: Path, doc: dict) -> Path:
    path = tmp_path / "lab.toml"
    path.write_text(dumps_toml(doc))
    return path


def assert_refused(res: subprocess.CompletedProcess, *needles: str) -> None:
    err = res.stderr
    assert res.returncode == 2, (res.returncode, err[-2000:])
    assert "Traceback" not in err, err
    for needle in needles:
        assert needle in err, (needle, err)


def _set(doc: dict, path: str, value) -> None:
    *parents, last = path.split(".")
    node = doc
    for p in parents:
        node = node[int(p)] if p.isdigit() else node.setdefault(p, {})
    node[last] = value


def test_the_loopback_lab_passes_the_check(loopback_doc, tmp_path):
    res = covfleet("check", "--config", str(write_doc(tmp_path, loopback_doc)))
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["robots"] == ["r1", "r2", "r3"] and summary["region_area_m2"] > 2


LAB_CASES = [
    # (dotted path, value, words the message must contain)
    ("region.vertices", [[0, 0], [1e300, 0], [1e300, 1e300], [0, 1e300]], ["region.vertices", "1e+300"]),
    ("region.vertices", [[0, 0], [1e-6, 0], [1e-6, 1e-6], [0, 1e-6]], ["region.vertices", "too small"]),
    ("bridge.pose_timeout", 1e9, ["bridge.pose_timeout", "1000000000.0", "less than or equal to 3"]),
    ("bridge.target_timeout", 86400, ["bridge.target_timeout", "86400"]),
    ("bridge.keepalive", 10, ["bridge.keepalive", "10", "less than or equal to 1"]),
    ("bridge.v_max", 1000, ["bridge.v_max", "1000"]),
    ("planner.period", 1e-9, ["planner.period", "1e-09"]),
    ("planner.period", 0.95, ["planner.period", "target_timeout"]),
    ("robots.0.marker", 60, ["robots[0].marker = 60", "DICT_4X4_50", "0..49"]),
    ("robots.0.marker", 10**20, ["robots[0].marker = 100000000000000000000", "0..49"]),
    ("robots.1.marker", 10, ["robots[1].marker 10", "also robot"]),
    ("robots.0.sensing_radius", "0.2", ["robots[0].sensing_radius", "'0.2'", "valid number"]),
    ("robots.0.sensing_radius", 1e308, ["robots[0].sensing_radius", "1e+308"]),
    ("robots.0.pattern", {"kind": "ellipse", "a": 0.3, "b": 0.1}, ["robots[0].pattern", "ellipse", "anisotropic"]),
    ("sim.initial_poses.r1", [5.0, 5.0, 0.0], ["sim.initial_poses.r1", "(5.0, 5.0)", "outside the region"]),
    ("robots.0.baud", 1234, ["robots[0].baud", "1234"]),
    ("tracker.fps", 1e9, ["tracker.fps", "1000000000.0"]),
    ("network.lease_ms", True, ["network.lease_ms", "True"]),
]


@pytest.mark.parametrize("field, value, needles", LAB_CASES, ids=[f"{c[0]}={c[1]!r}"[:40] for c in LAB_CASES])
def test_bad_lab_values_are_refused_by_check_and_the_services(loopback_doc, tmp_path, field, value, needles):
    doc = copy.deepcopy(loopback_doc)
    _set(doc, field, value)
    path = write_doc(tmp_path, doc)
    assert_refused(covfleet_main("check", "--config", str(path)), *needles)
    if field.startswith(("bridge", "planner", "region")):  # what the services themselves say at start
        assert_refused(covfleet_main("planner", "--config", str(path)), *needles)


def test_more_robots_than_a_snapshot_carries_are_refused(loopback_doc, tmp_path):
    doc = copy.deepcopy(loopback_doc)
    doc["tracker"]["dictionary"] = "DICT_4X4_1000"
    doc["robots"] = [{"id": f"r{k}", "marker": 10 + k} for k in range(257)]
    doc.pop("sim", None)
    assert_refused(covfleet_main("check", "--config", str(write_doc(tmp_path, doc))), "robots", "at most 256")


def test_a_lab_without_region_stops_the_planner_with_exit_2(loopback_doc, tmp_path):
    doc = copy.deepcopy(loopback_doc)
    del doc["region"]
    doc.pop("sim", None)
    path = write_doc(tmp_path, doc)
    assert_refused(covfleet("planner", "--config", str(path)), "region", "[region]")
    assert_refused(covfleet("check", "--config", str(path)), "region")


def test_tracker_detect_refuses_huge_coordinates(loopback_doc, tmp_path):
    doc = copy.deepcopy(loopback_doc)
    doc["tracker"]["reference"][0]["position"] = [1e300, 0.0]
    image = tmp_path / "frame.png"
    image.write_bytes(b"")  # never read: the lab file is refused first
    assert_refused(covfleet("tracker", "detect", "--config", str(write_doc(tmp_path, doc)), str(image)),
                   "tracker.reference[0].position", "1e+300")


# -- scenarios ----------------------------------------------------------------------------

def scenario(name: str = "study2_awgv.json") -> dict:
    return json.loads((SCENARIOS / name).read_text())


SCENARIO_CASES = [
    ("region", lambda d: d.update(region=[[0, 0], [1e200, 0], [1e200, 1e200], [0, 1e200]]), ["region", "1e+200"]),
    ("radius", lambda d: d["agents"][0].update(sensing_radius=1e308), ["agents[0].sensing_radius", "1e+308"]),
    ("string", lambda d: d["agents"][0].update(sensing_radius="0.2"), ["agents[0].sensing_radius", "'0.2'"]),
    ("steps", lambda d: d.update(steps=10**12), ["steps", "1000000000000"]),
    ("tiny", lambda d: d.update(region=[[0, 0], [1e-6, 0], [1e-6, 1e-6], [0, 1e-6]]), ["region", "too small"]),
    ("ellipse", lambda d: d["agents"][0].update(pattern={"kind": "ellipse", "a": 0.3, "b": 0.1}),
     ["agents[0]", "ellipse", "anisotropic"]),
    ("ascii", lambda d: d["agents"][0].update(id="robot-é"), ["agents[0].id", "robot-é"]),
    ("many", lambda d: d.update(agents=[{"id": f"a{k}", "position": [0, 0], "sensing_radius": 0.1}
                                        for k in range(10_000)]), ["agents", "at most 256"]),
    ("heading", lambda d: d["agents"][0].update(position=[0.0, "0.1"]), ["agents[0].position[1]", "'0.1'"]),
]


@pytest.mark.parametrize("name, mutate, needles", SCENARIO_CASES, ids=[c[0] for c in SCENARIO_CASES])
def test_bad_scenarios_are_refused_by_evaluate_and_simulate(tmp_path, name, mutate, needles):
    doc = scenario()
    mutate(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    assert_refused(covfleet_main("evaluate", str(path)), *needles)
    out = tmp_path / "out"
    assert_refused(covfleet_main("simulate", str(path), "--out", str(out), "--steps", "2", "--no-figure"), *needles)
    assert not (out / "run.mcap").exists() and not (out / "run.mcap.part").exists()


def test_simulate_writes_run_mcap_and_no_part_file(tmp_path):
    out = tmp_path / "out"
    res = covfleet("simulate", str(SCENARIOS / "study2_awgv.json"), "--out", str(out), "--steps", "3", "--no-figure")
    assert res.returncode == 0, res.stderr
    assert (out / "run.mcap").exists() and not (out / "run.mcap.part").exists()
