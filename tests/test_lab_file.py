"""Bad lab files are refused at start with the field and the reason; good ones load."""
import math
import subprocess
import sys
from pathlib import Path

import pytest

from common.files.lab import LabConfigError, load_lab, parse_lab
from tests.cli_helpers import covfleet_in_process

ROOT = Path(__file__).resolve().parents[1]
SQUARE = [[0, 0], [1, 0], [1, 1], [0, 1]]


def robot(i, **kw):
    return {"id": f"r{i}", "marker": 10 + i, **kw}


@pytest.mark.parametrize("doc,field,reason", [
    ({"region": {"vertices": [[0, 0], [1, 0], [0.5, 0.2], [1, 1], [0, 1]]}}, "region.vertices", "not convex"),
    ({"region": {"vertices": [[0, 0], [1, 1], [1, 0], [0, 1]]}}, "region.vertices", "not simple"),
    ({"region": {"vertices": [[0, 0], [1, 0], [2, 0]]}}, "region.vertices", "zero area"),
    ({"robots": [robot(1), {"id": "r1", "marker": 20}]}, "r1", "used twice"),
    ({"robots": [robot(1), {"id": "r2", "marker": 11}]}, "marker 11", "also robot"),
    ({"robots": [robot(1, sensing_radius=-0.3)]}, "robots[0].sensing_radius", "greater than 0"),
    ({"robots": [robot(1, uncertainty=-0.01)]}, "robots[0].uncertainty", "greater than or equal to 0"),
    ({"robots": [robot(1, sensing_radius=0.3, uncertainty=0.4)]}, "robots[0]", "must be smaller than sensing_radius"),
    ({"robots": [robot(1, port="")]}, "robots[0].port", "at least 1 character"),
    ({"tracker": {"dictionary": "DICT_9X9_50"}}, "tracker.dictionary", "unknown ArUco dictionary"),
    ({"tracker": {"reference": [{"id": 11, "position": [0, 0], "size": 0.1}]}, "robots": [robot(1)]},
     "tracker.reference[0].id 11", "also used"),
    ({"planner": {"scheme": "voronoi"}}, "planner.scheme", "'power', 'awgv' or 'anisotropic'"),
    ({"network": {"lease_ms": 0}}, "network.lease_ms", "greater than or equal to 100"),
    ({"bridge": {"v_max": float("nan")}}, "bridge.v_max", "finite"),
    ({"robots": [robot(1, colour="red")]}, "robots[0].colour", "Extra inputs are not permitted"),
])
def test_bad_lab_documents_name_field_and_reason(doc, field, reason):
    with pytest.raises(LabConfigError) as err:
        parse_lab(doc, source="lab.toml")
    msg = str(err.value)
    assert field in msg and reason in msg, msg


def test_shipped_deploy_lab_file_is_valid():
    lab = load_lab(ROOT / "deploy" / "lab.toml")
    assert len(lab.robots) == 3 and lab.planner.scheme == "awgv"
    assert not lab.network.multicast_scouting
    assert all(r.sensing_radius == 0.3 and r.uncertainty == 0.032 for r in lab.robots)


def run_cli(*args, timeout=30):
    """`covfleet ARGS` as a process: the exit status systemd sees (RestartPreventExitStatus=2)."""
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def run_main(*args, timeout=30):
    """`covfleet ARGS` in this process (tests/cli_helpers.py): the same main(), its status and
    output, without a fresh interpreter's imports for each refusal."""
    return covfleet_in_process(*args, timeout=timeout)


def test_services_refuse_a_bad_file_at_start(tmp_path):
    bad = tmp_path / "lab.toml"
    bad.write_text('[region]\nvertices = [[0, 0], [1, 0], [0.5, 0.2], [1, 1], [0, 1]]\n')
    # the planner as systemd starts it (a process), the others through the same main()
    for run, service in ((run_cli, ["planner"]), (run_main, ["bridge", "--robot", "r1"]), (run_main, ["recorder"]),
                         (run_main, ["sim"])):
        res = run(*service, "--config", str(bad))
        assert res.returncode == 2, (service, res.stderr)
        assert "region.vertices" in res.stderr and "not convex" in res.stderr, res.stderr
        assert "Traceback" not in res.stderr


def test_unreadable_and_non_toml_files(tmp_path):
    res = run_main("planner", "--config", str(tmp_path / "missing.toml"))
    assert res.returncode == 2 and "cannot read the lab file" in res.stderr
    junk = tmp_path / "junk.toml"
    junk.write_text("this is [not toml")
    res = run_main("planner", "--config", str(junk))
    assert res.returncode == 2 and "not valid TOML" in res.stderr


def test_bridge_refuses_a_missing_serial_port(tmp_path):
    lab = tmp_path / "lab.toml"
    lab.write_text('[region]\nvertices = [[0, 0], [1, 0], [1, 1], [0, 1]]\n'
                   '[[robots]]\nid = "r1"\nmarker = 10\nport = "/dev/ttyUSB-covfleet-missing"\n')
    res = run_cli("bridge", "--robot", "r1", "--config", str(lab))  # as systemd starts it
    assert res.returncode == 2, res.stderr
    assert "robots[r1].port" in res.stderr and "no such serial port" in res.stderr
    res = run_main("bridge", "--robot", "r9", "--config", str(lab))
    assert res.returncode == 2 and "no robot with id 'r9'" in res.stderr


@pytest.mark.parametrize("args,says", [
    (["up", "--robots", "0"], "--robots 0: need 1..256"),
    (["up", "--robots", "257"], "--robots 257: need 1..256"),
    (["up", "--seconds", "0"], "--seconds 0.0: must be more than 0"),
    (["up", "--seconds", "nan"], "--seconds nan: must be more than 0"),
    (["up", "--lab", "a b"], "--lab: name = 'a b'"),
    (["demo", "--seconds", "-1"], "--seconds -1.0: must be more than 0"),
    (["up", "--out", "{file}/run"], "cannot make the output folder (Not a directory)"),
    (["demo", "--out", "{file}"], "cannot make the output folder (File exists)"),
])
def test_up_refuses_bad_arguments_before_starting_anything(tmp_path, args, says):
    out = tmp_path / "run"
    a_file = tmp_path / "a-file"
    a_file.write_text("not a folder")
    args = [a.format(file=a_file) for a in args]
    res = run_main(*args, *(() if "--out" in args else ("--out", str(out))))
    assert res.returncode == 2, res.stderr
    assert says in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert not out.exists() and a_file.read_text() == "not a folder"  # no lab was written or started


def test_systemd_units_run_real_commands_and_keep_retrying():
    import configparser
    import shlex

    from services.cli import build_parser

    units = sorted((ROOT / "deploy" / "systemd").glob("*.service"))
    assert {u.name for u in units} >= {"covfleet-router.service", "covfleet-planner.service", "covfleet-recorder.service",
                                      "covfleet-tracker.service", "covfleet-bridge@.service"}
    for unit in units:
        ini = configparser.ConfigParser(interpolation=None, strict=False)
        ini.optionxform = str  # systemd keys are case-sensitive
        ini.read(unit)
        service = ini["Service"]
        argv = shlex.split(service["ExecStart"].replace("%i", "r1"))
        assert argv[0] == "/opt/covfleet/venv/bin/covfleet", unit.name  # deploy/install.sh's venv
        args = build_parser().parse_args(argv[1:])  # SystemExit on a renamed command or option
        assert args.config == "/etc/covfleet/lab.toml" and getattr(args, "func", None), unit.name
        assert unit.name.removeprefix("covfleet-").split("@")[0].split(".")[0] == argv[1], unit.name
        assert service["KillSignal"] == "SIGTERM" and service["Restart"] == "on-failure", unit.name
        # a bad lab file (exit 2) stops the unit; other failures retry (tests/test_deploy.py)
        assert service["RestartPreventExitStatus"] == "2", unit.name
    bridge = (ROOT / "deploy" / "systemd" / "covfleet-bridge@.service").read_text()
    assert "--robot %i" in bridge and "dialout" in bridge


def test_dumps_toml_round_trips_the_shapes_a_lab_file_has():
    import tomllib

    from services.lab.labfile import dumps_toml

    doc = {"name": 'lab "7"', "region": {"vertices": [[0.0, 0.0], [1.5, 0.0], [1.0, 1.0]]},
           "bridge": {"switch_baud": True, "v_max": 0.25, "keepalive": 1},
           "sim": {"initial_poses": {"r1": [0.1, 0.2, -1.5]}},
           "tracker": {"dictionary": "DICT_4X4_50", "reference": [{"id": 0, "position": [0, 0], "size": 0.15},
                                                                   {"id": 1, "position": [1, 0], "size": 0.15}]},
           "robots": [{"id": "r1", "marker": 10}, {"id": "r2", "marker": 11, "port": "/dev/serial/by-id/a b"}]}
    assert tomllib.loads(dumps_toml(doc)) == doc
    with pytest.raises(ValueError, match="nan"):
        dumps_toml({"bridge": {"v_max": math.nan}})


@pytest.mark.parametrize("robots", [1, 3, 8])
def test_the_generated_loopback_lab_is_the_experiment_on_127_0_0_1(tmp_path, robots):
    from shapely import Point

    from services.lab.labfile import EXPERIMENT_START, write_sim_lab

    path, lab = write_sim_lab(tmp_path, robots=robots)
    assert load_lab(path) == lab and [r.id for r in lab.robots] == [f"r{k}" for k in range(1, robots + 1)]
    assert all(e.startswith("tcp/127.0.0.1:") for e in lab.network.connect + lab.network.router_listen)
    assert not lab.network.multicast_scouting
    assert all((r.sensing_radius, r.uncertainty) == (0.3, 0.032) for r in lab.robots)
    poses = [lab.sim.initial_poses[r.id] for r in lab.robots]
    assert [tuple(p) for p in poses[:3]] == EXPERIMENT_START[:robots]
    region = lab.region_polygon().shrunk(0.032)
    assert all(region.covers(Point(p[0], p[1])) for p in poses)
    assert all(math.dist(p[:2], q[:2]) > 0.15 for i, p in enumerate(poses) for q in poses[i + 1:])
    assert all(str(tmp_path.resolve() / "tty") == str(Path(r.port).parent) for r in lab.robots)
    _, fixed = write_sim_lab(tmp_path / "fixed", robots=robots, router_port=47999)
    assert fixed.network.connect == fixed.network.router_listen == ["tcp/127.0.0.1:47999"]
    with pytest.raises(ValueError, match="robots: 0"):
        write_sim_lab(tmp_path, robots=0)


@pytest.mark.parametrize("pattern,field,reason", [
    ({"kind": "ellipse", "a": 0.2, "b": 0.1, "offset": [0.3, 0.0]}, "pattern", "outside its own ellipse"),
    ({"kind": "ellipse", "a": -0.2, "b": 0.1}, "pattern.a = -0.2", "greater than 0"),
    ({"kind": "cone", "a": 0.2}, "pattern", "cone"),
])
def test_a_bad_sensing_pattern_is_refused_naming_the_field(pattern, field, reason):
    with pytest.raises(LabConfigError) as err:
        parse_lab({"planner": {"scheme": "anisotropic"}, "robots": [robot(1, pattern=pattern)]})
    msg = str(err.value)
    assert "robots[0]." + field in msg and reason in msg, msg


def test_the_generated_anisotropic_lab_gives_every_robot_its_pattern_and_start_heading(tmp_path):
    from services.lab.labfile import ANISOTROPIC_PATTERN, ANISOTROPIC_START, write_sim_lab

    _, lab = write_sim_lab(tmp_path, scheme="anisotropic")
    assert lab.planner.scheme == "anisotropic"
    for r, start in zip(lab.robots, ANISOTROPIC_START):
        assert r.pattern.model_dump(mode="json") == ANISOTROPIC_PATTERN and r.rotation_gain > 1
        assert tuple(lab.sim.initial_poses[r.id]) == start
    _, disks = write_sim_lab(tmp_path / "awgv")
    assert all(r.pattern is None and r.rotation_gain == 1.0 for r in disks.robots)
