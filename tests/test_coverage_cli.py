"""`covfleet evaluate | simulate | studies` through the real command: every shipped scenario,
the documented output keys, status 2 with the field and value for a bad scenario, and the
chapter's point of study IV."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from services.cli import main

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = sorted((ROOT / "scenarios").glob("*.json"))
IDS = [p.stem for p in SCENARIOS]


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_scenarios_are_shipped():
    assert len(SCENARIOS) >= 5


@pytest.mark.parametrize("path", SCENARIOS, ids=IDS)
def test_evaluate_json_on_every_scenario(capsys, path):
    code, out, err = _run(capsys, "evaluate", str(path), "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert {"H", "Hr", "Ha", "agents"} <= set(doc)
    scenario = json.loads(path.read_text())
    assert [a["id"] for a in doc["agents"]] == [a["id"] for a in scenario["agents"]]
    for a in doc["agents"]:
        assert set(a) == {"id", "cell_area", "u", "omega"}
        assert len(a["u"]) == 2 and all(math.isfinite(v) for v in a["u"])
        assert a["cell_area"] >= 0
    assert 0 < doc["Hr"] <= 100 + 1e-9 and 0 < doc["Ha"] <= 100 + 1e-9
    # H is the sum of the cells' φ-weighted areas in the disk schemes (14)(6); anisotropic adds W_c.
    cells = sum(a["cell_area"] for a in doc["agents"])
    if scenario["scheme"] == "anisotropic":
        assert cells <= doc["H"] + 1e-9
    else:
        assert cells == pytest.approx(doc["H"], rel=1e-6)
    if scenario["scheme"] != "anisotropic":
        assert all(a["omega"] == 0 for a in doc["agents"])


def test_evaluate_gains_scale_the_raw_laws(capsys, tmp_path):
    scenario = json.loads((ROOT / "scenarios" / "study2_awgv.json").read_text())
    _, out, _ = _run(capsys, "evaluate", str(ROOT / "scenarios" / "study2_awgv.json"), "--json")
    base = json.loads(out)
    for a in scenario["agents"]:
        a["gain"] = 2.5
    p = tmp_path / "gains.json"
    p.write_text(json.dumps(scenario))
    _, out, _ = _run(capsys, "evaluate", str(p), "--json")
    scaled = json.loads(out)
    assert scaled["H"] == pytest.approx(base["H"])
    for a, b in zip(base["agents"], scaled["agents"]):
        assert b["u"] == pytest.approx([2.5 * v for v in a["u"]], abs=1e-12)


def test_evaluate_table(capsys):
    code, out, _ = _run(capsys, "evaluate", str(ROOT / "scenarios" / "lab_experiment.json"))
    assert code == 0
    assert "H_r" in out and "H_a" in out and "r1" in out and "r3" in out


@pytest.mark.parametrize("path", SCENARIOS, ids=IDS)
def test_simulate_on_every_scenario(capsys, tmp_path, path):
    out_dir = tmp_path / "run"
    code, out, err = _run(capsys, "simulate", str(path), "--out", str(out_dir), "--steps", "6")
    assert code == 0, err
    doc = json.loads((out_dir / "metrics.json").read_text())
    assert doc["steps"] <= 6
    per = doc["per_step"]
    assert len(per["H"]) == len(per["Hr"]) == len(per["Ha"]) == len(per["t"]) == doc["steps"] + 1
    final = doc["final"]
    assert {"H", "Hr", "Ha", "poses"} <= set(final)
    assert final["H"] == per["H"][-1] and final["Ha"] == per["Ha"][-1]
    ids = [a["id"] for a in json.loads(path.read_text())["agents"]]
    assert [p["id"] for p in final["poses"]] == ids
    assert all(len(p["position"]) == 2 and math.isfinite(p["heading"]) for p in final["poses"])
    png = (out_dir / "figure.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000  # four drawn panels, not an empty canvas
    assert "metrics.json" in out


def test_simulate_through_the_installed_command(tmp_path):
    """The console entry point, as a user runs it (no terminal: no progress bar on stderr)."""
    exe = Path(sys.executable).parent / "covfleet"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "services.cli"]
    proc = subprocess.run(cmd + ["simulate", str(ROOT / "scenarios" / "lab_experiment.json"), "--out",
                                 str(tmp_path), "--steps", "3"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "\r" not in proc.stderr
    assert (tmp_path / "metrics.json").exists() and (tmp_path / "figure.png").exists()


def test_progress_bar_on_a_terminal():
    import os
    import pty

    from services.coverage.commands import ProgressBar

    master, slave = pty.openpty()
    try:
        with os.fdopen(slave, "w", closefd=True) as stream:
            bar = ProgressBar("run", stream=stream)
            assert bar.enabled

            class S:
                Ha, Hr = 50.0, 40.0
            bar(0, 10, S()); bar(10, 10, S()); bar.close()
        import select

        chunks = []
        while select.select([master], [], [], 0.5)[0]:
            try:
                data = os.read(master, 4096)
            except OSError:  # the slave side is closed: everything has been read
                break
            if not data:
                break
            chunks.append(data)
        text = b"".join(chunks).decode()
    finally:
        os.close(master)
    assert "[" + "#" * 30 + "] 10/10" in text and "H_a  50.0 %" in text, text


def _bad(tmp_path, doc) -> Path:
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(doc))
    return p


@pytest.mark.parametrize("command", ["evaluate", "simulate"])
def test_bad_scenario_exits_2_naming_field_and_value(capsys, tmp_path, command):
    doc = json.loads((ROOT / "scenarios" / "study1_power.json").read_text())
    doc["agents"][3]["sensing_radius"] = -0.25
    args = [command, str(_bad(tmp_path, doc))] + (["--out", str(tmp_path / "o")] if command == "simulate" else [])
    code, out, err = _run(capsys, *args)
    assert code == 2
    assert "agents[3].sensing_radius" in err and "-0.25" in err, err
    assert "Traceback" not in err and out == ""
    assert not (tmp_path / "o").exists()


def test_bad_region_exits_2_with_the_region_problem(capsys, tmp_path):
    doc = json.loads((ROOT / "scenarios" / "study1_power.json").read_text())
    doc["region"] = [[0, 0], [1, 0], [0.5, 0.1], [1, 1], [0, 1]]
    code, _, err = _run(capsys, "evaluate", str(_bad(tmp_path, doc)), "--json")
    assert code == 2 and "region" in err and "not convex" in err and "[0.5, 0.1]" in err, err


def test_polygon_pattern_without_its_agent_exits_2(capsys, tmp_path):
    # used to escape as a PatternError traceback from Scenario.build (status 1)
    doc = json.loads((ROOT / "scenarios" / "study3_anisotropic.json").read_text())
    doc["agents"][2]["pattern"] = {"kind": "polygon", "vertices": [[1, 1], [2, 1], [2, 2]]}
    code, out, err = _run(capsys, "evaluate", str(_bad(tmp_path, doc)), "--json")
    assert code == 2 and out == "", (code, out)
    assert "agents[2].pattern" in err and "strictly inside" in err, err


def test_unknown_key_exits_2(capsys, tmp_path):
    doc = json.loads((ROOT / "scenarios" / "study1_power.json").read_text())
    doc["agnets"] = []
    code, _, err = _run(capsys, "evaluate", str(_bad(tmp_path, doc)))
    assert code == 2 and "agnets" in err, err


def test_bad_scenario_through_a_subprocess(tmp_path):
    p = _bad(tmp_path, {"scheme": "awgv", "region": [[0, 0], [1, 0], [0, 1]], "agents": []})
    proc = subprocess.run([sys.executable, "-m", "services.cli", "evaluate", str(p)],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2
    assert "agents" in proc.stderr and "Traceback" not in proc.stderr


def test_study_four_loses_most_of_study_three_coverage(capsys, tmp_path):
    """The chapter's point: inscribed circles lose most of the ellipses' coverage (H_r far lower)
    while using their own (smaller) disks fully (H_a near 100)."""
    finals = {}
    for name in ("study3_anisotropic", "study4_inscribed_circles"):
        code, _, err = _run(capsys, "simulate", str(ROOT / "scenarios" / f"{name}.json"), "--out",
                            str(tmp_path / name), "--steps", "150", "--no-figure")
        assert code == 0, err
        finals[name] = json.loads((tmp_path / name / "metrics.json").read_text())["final"]
    three, four = finals["study3_anisotropic"], finals["study4_inscribed_circles"]
    assert four["Hr"] < 0.6 * three["Hr"], (three, four)
    assert four["Ha"] > 95.0, four
    assert three["Hr"] > 70.0, three


def test_lab_experiment_reaches_the_chapter_global_optimum(capsys, tmp_path):
    """The experiment's claim (§2.5): at the end each guaranteed disk S_i^g lies in its AWGV cell,
    so H_a reaches ~100 % (the chapter's robots reached 98.95 %)."""
    code, _, err = _run(capsys, "simulate", str(ROOT / "scenarios" / "lab_experiment.json"), "--out",
                        str(tmp_path), "--no-figure")
    assert code == 0, err
    doc = json.loads((tmp_path / "metrics.json").read_text())
    assert doc["initial"]["Ha"] == pytest.approx(83.7, abs=1.5)
    assert doc["final"]["Ha"] > 98.95
    assert doc["converged"]
    final = {p["id"]: p["position"] for p in doc["final"]["poses"]}
    scenario = json.loads((ROOT / "scenarios" / "lab_experiment.json").read_text())
    for a in scenario["agents"]:
        a["position"] = final[a["id"]]
    p = tmp_path / "final.json"
    p.write_text(json.dumps(scenario))
    _, out, _ = _run(capsys, "evaluate", str(p), "--json")
    for a in json.loads(out)["agents"]:
        assert a["cell_area"] == pytest.approx(math.pi * (0.3 - 0.032) ** 2, rel=2e-3)  # S_i^g ⊂ G_i


def test_figure_geometry_of_every_cell_shape(tmp_path):
    """Cells come as polygons with holes, several pieces, collections with stray lines, or empty."""
    import numpy as np
    import shapely
    from matplotlib.path import Path as MplPath

    from common.coverage.region import CHAPTER_REGION_VERTICES, make_region
    from services.figures import Configuration, _rings_path, coverage_figure

    ring = shapely.Point(0, 0).buffer(0.2).difference(shapely.Point(0, 0).buffer(0.05))
    two = shapely.MultiPolygon([shapely.box(0, 0, 0.1, 0.1), shapely.box(0.2, 0, 0.3, 0.1)])
    mixed = shapely.GeometryCollection([shapely.box(0, 0, 0.1, 0.1), shapely.LineString([(0, 0), (1, 1)])])
    moves = lambda g: int((_rings_path(g).codes == MplPath.MOVETO).sum())  # noqa: E731
    assert moves(ring) == 2 and moves(two) == 2 and moves(mixed) == 1
    assert _rings_path(shapely.Polygon()) is None
    region = make_region(CHAPTER_REGION_VERTICES)
    pos = np.array([[0.0, 0.0], [0.2, 0.05], [-0.3, -0.3]])
    config = Configuration(positions=pos, cells=[ring, two, shapely.Polygon()],
                           sensing=[shapely.Point(p).buffer(0.25) for p in pos],
                           headings=np.zeros(3), uncertainty=np.array([0.02, 0.0, 0.03]))
    out = coverage_figure(tmp_path / "f.png", region, np.stack([pos, pos + 0.01]), config, config,
                          np.array([0.0, 0.1]), np.array([50.0, 60.0]), np.array([40.0, 45.0]))
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_studies_command_table_and_outputs(capsys, tmp_path):
    """`covfleet studies` on short copies of the shipped studies: every row beside the chapter's."""
    folder = tmp_path / "short"
    folder.mkdir()
    for path in SCENARIOS:
        doc = json.loads(path.read_text())
        doc["steps"] = 4
        (folder / path.name).write_text(json.dumps(doc))
    code, out, err = _run(capsys, "studies", "--scenarios", str(folder), "--out", str(tmp_path / "out"))
    assert code == 0, err
    for study, ha, hr in (("I", "90.0", "88.9"), ("II", "94.0", "70.0"), ("III", "91.3", "93.5"), ("IV", "100.0", "35.2")):
        row = next(line for line in out.splitlines() if line.split()[:1] == [study])
        assert ha in row and hr in row, row
    assert "98.95" in out and "less of the region than study III" in out
    rows = json.loads((tmp_path / "out" / "studies.json").read_text())
    assert [r["study"] for r in rows] == ["I", "II", "III", "IV", "lab"]
    assert all(r["steps"] <= 4 and 0 < r["Hr"] <= 100 for r in rows)
    assert (tmp_path / "out" / "study3_anisotropic" / "figure.png").exists()
    code, out, _ = _run(capsys, "studies", "--scenarios", str(folder), "--json")
    assert code == 0 and json.loads(out)[3]["chapter_Hr"] == 35.2
    (folder / "study2_awgv.json").unlink()
    code, _, err = _run(capsys, "studies", "--scenarios", str(folder))
    assert code == 2 and "study2_awgv.json" in err and "missing" in err


@pytest.mark.parametrize("extra, message", [
    (["--dt", "inf"], "--dt must be a number of seconds in 1e-6..10, got inf"),
    (["--dt", "0"], "--dt must be a number of seconds in 1e-6..10, got 0.0"),
    (["--steps", "-1"], "--steps must be in 0..100000, got -1"),
    (["--steps", str(10**12)], "--steps must be in 0..100000, got 1000000000000"),
])
def test_simulate_refuses_bad_overrides(capsys, tmp_path, extra, message):
    code, out, err = _run(capsys, "simulate", str(ROOT / "scenarios" / "lab_experiment.json"),
                          "--out", str(tmp_path / "o"), *extra)
    assert code == 2 and message in err and "Traceback" not in err, err
    assert not (tmp_path / "o").exists()


def test_simulate_and_studies_refuse_an_output_they_cannot_create(capsys, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    code, _, err = _run(capsys, "simulate", str(ROOT / "scenarios" / "lab_experiment.json"),
                        "--out", str(blocker / "run"))
    assert code == 2 and "cannot create the directory" in err and str(blocker / "run") in err, err
    code, _, err = _run(capsys, "studies", "--out", str(blocker))
    assert code == 2 and "exists and is not a directory" in err, err
