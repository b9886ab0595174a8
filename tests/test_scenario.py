"""The scenario file model: every shipped scenario loads; bad files name the field and the value."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from common.coverage.region import CHAPTER_REGION_VERTICES
from common.files.scenario import ScenarioError, load_scenario, parse_scenario

SCENARIOS = sorted((Path(__file__).resolve().parent.parent / "scenarios").glob("*.json"))


def _doc(**over):
    doc = {
        "description": "test",
        "scheme": "awgv",
        "region": CHAPTER_REGION_VERTICES,
        "agents": [
            {"id": "a", "position": [-0.2, 0.0], "sensing_radius": 0.2, "uncertainty": 0.02},
            {"id": "b", "position": [0.2, 0.0], "sensing_radius": 0.25},
        ],
        "dt": 0.05,
        "steps": 10,
    }
    doc.update(over)
    return doc


def _error(doc) -> str:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(doc)
    return str(info.value)


def test_shipped_scenarios_exist_and_load():
    names = {p.name for p in SCENARIOS}
    assert {"study1_power.json", "study2_awgv.json", "study3_anisotropic.json",
            "study4_inscribed_circles.json", "lab_experiment.json"} <= names
    for path in SCENARIOS:
        scenario = load_scenario(path)
        assert scenario.description, f"{path.name} must say where its numbers come from"
        assert scenario.dt > 0 and scenario.steps > 0


def test_studies_follow_the_chapter_setup():
    by = {p.stem: load_scenario(p) for p in SCENARIOS}
    for name in ("study1_power", "study2_awgv", "study3_anisotropic", "study4_inscribed_circles"):
        s = by[name]
        assert len(s.agents) == 8
        assert [list(v) for v in s.region] == CHAPTER_REGION_VERTICES
        assert s.density.kind == "uniform"
    assert by["study1_power"].scheme == "power"
    assert by["study2_awgv"].scheme == "awgv"
    assert len({a.sensing_radius for a in by["study1_power"].agents}) > 1, "radii must be heterogeneous"
    assert all(a.uncertainty > 0 for a in by["study2_awgv"].agents)
    lab = by["lab_experiment"]
    assert lab.scheme == "awgv" and len(lab.agents) == 3
    assert all(a.sensing_radius == 0.3 and a.uncertainty == 0.032 for a in lab.agents)


def test_study_four_replaces_each_ellipse_by_its_inscribed_circle():
    by = {p.stem: load_scenario(p) for p in SCENARIOS}
    three, four = by["study3_anisotropic"], by["study4_inscribed_circles"]
    assert three.scheme == four.scheme == "anisotropic"
    for e, c in zip(three.agents, four.agents):
        assert e.pattern.kind == "ellipse" and c.pattern.kind == "disk"
        assert e.position == c.position and e.heading == c.heading
        assert c.pattern.radius == pytest.approx(min(e.pattern.a, e.pattern.b))
        assert e.pattern.offset == (0.0, 0.0)  # so the circle's centre is the agent, as the disk pattern assumes


def test_defaults():
    s = parse_scenario(_doc(agents=[{"id": "a", "position": [0, 0], "sensing_radius": 0.2}]))
    a = s.agents[0]
    assert (a.heading, a.uncertainty, a.gain, a.rotation_gain, a.pattern) == (0.0, 0.0, 1.0, 1.0, None)
    assert s.density.kind == "uniform"


@pytest.mark.parametrize(
    "change, field, value",
    [
        ({"scheme": "voronoi"}, "scheme", "voronoi"),
        ({"dt": -0.1}, "dt", "-0.1"),
        ({"steps": "many"}, "steps", "many"),
        ({"speed": 3}, "speed", "3"),
        ({"region": [[0, 0], [1, 0]]}, "region", "[[0, 0], [1, 0]]"),
    ],
)
def test_bad_top_level_field_named_with_value(change, field, value):
    msg = _error(_doc(**change))
    assert field in msg and value in msg, msg


def test_bad_agent_fields_named():
    doc = _doc()
    doc["agents"][1]["sensing_radius"] = -0.3
    msg = _error(doc)
    assert "agents[1].sensing_radius" in msg and "-0.3" in msg, msg

    doc = _doc()
    doc["agents"][0]["colour"] = "red"
    msg = _error(doc)
    assert "agents[0].colour" in msg and "red" in msg, msg

    doc = _doc()
    doc["agents"][0]["pattern"] = {"kind": "ellipse", "a": 0.3, "b": 0}
    msg = _error(doc)
    assert "agents[0].pattern.b" in msg and "0" in msg, msg


def test_region_problems_come_from_make_region():
    msg = _error(_doc(region=[[0, 0], [1, 0], [1, 1], [0.9, 0.2], [0, 1]]))
    assert "region" in msg and "not convex" in msg and "[0.9, 0.2]" in msg, msg
    msg = _error(_doc(region=[[0, 0], [1, 0], [2, 0]]))
    assert "region" in msg, msg


def test_agent_consistency_checks():
    doc = _doc()
    doc["agents"][1]["position"] = [3.0, 0.0]
    msg = _error(doc)
    assert "agents[1]" in msg and "'b'" in msg and "[3.0, 0.0]" in msg and "outside" in msg, msg

    doc = _doc()
    doc["agents"][1]["id"] = "a"
    assert "used by two agents" in _error(doc)

    doc = _doc()
    doc["agents"][0]["uncertainty"] = 0.5
    msg = _error(doc)
    assert "uncertainty 0.5" in msg, msg

    doc = _doc(scheme="power")
    doc["agents"][0]["pattern"] = {"kind": "ellipse", "a": 0.3, "b": 0.1}
    msg = _error(doc)
    assert "agents[0]" in msg and "ellipse" in msg and "anisotropic" in msg, msg


def test_load_scenario_file_errors(tmp_path):
    missing = tmp_path / "nope.json"
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(missing)
    bad = tmp_path / "bad.json"
    bad.write_text("{\"scheme\": ", encoding="utf-8")
    with pytest.raises(ScenarioError, match="not valid JSON at line 1"):
        load_scenario(bad)
    arr = tmp_path / "arr.json"
    arr.write_text("[1, 2]", encoding="utf-8")
    with pytest.raises(ScenarioError, match="JSON object"):
        load_scenario(arr)
    nan = tmp_path / "nan.json"
    nan.write_text(json.dumps(_doc(dt=float("nan"))), encoding="utf-8")
    with pytest.raises(ScenarioError, match="dt"):
        load_scenario(nan)


@pytest.mark.parametrize("vertices, reason", [
    ([[0.1, 0.1], [0.2, 0.1], [0.2, 0.2]], "strictly inside"),              # agent outside its own pattern
    ([[-0.1, -0.1], [0.1, 0.1], [0.1, -0.1], [-0.1, 0.1]], "not form a simple polygon"),  # bow tie
])
def test_bad_polygon_pattern_is_refused_when_the_file_is_read(vertices, reason):
    doc = _doc(scheme="anisotropic")
    doc["agents"][0]["pattern"] = {"kind": "polygon", "vertices": vertices}
    msg = _error(doc)
    assert "agents[0].pattern" in msg and reason in msg, msg


def test_whole_agent_check_does_not_repeat_the_agent_object():
    doc = _doc()
    doc["agents"][0]["uncertainty"] = 0.5
    msg = _error(doc)
    assert "agents[0]: uncertainty 0.5 must be smaller than sensing_radius 0.2" in msg, msg
    assert "got {" not in msg, msg


def test_ellipse_that_leaves_its_agent_outside_is_refused():
    doc = _doc(scheme="anisotropic")
    doc["agents"][1]["pattern"] = {"kind": "ellipse", "a": 0.2, "b": 0.1, "offset": [0.25, 0.0]}
    msg = _error(doc)
    assert "agents[1].pattern" in msg and "[0.25, 0.0] puts the agent outside its own ellipse" in msg, msg


AMIGO = {"footprint": [[-0.17, -0.1395], [0.16, -0.1395], [0.16, 0.1395], [-0.17, 0.1395]]}


def test_bodies_are_every_agents_or_none_and_their_start_keeps_them_apart():
    from common.bodies import AMIGO_FOOTPRINT, BODY_CLEARANCE, Body

    # the shipped lab run says its bodies, the chapter's studies are points
    for path in SCENARIOS:
        scenario = load_scenario(path)
        if path.stem == "lab_anisotropic":
            rule = scenario.body_rule()
            assert scenario.separate_bodies is True and rule is not None and rule.clearance == BODY_CLEARANCE
            assert all(b == Body(AMIGO_FOOTPRINT) for b in rule.bodies.values())
            assert rule.uncertainty == {a.id: a.uncertainty for a in scenario.agents}
        else:
            assert scenario.body_rule() is None and not scenario.has_bodies, path.name
    wide = [[x * 2.0, y * 2.0] for x, y in CHAPTER_REGION_VERTICES]
    doc = _doc(region=wide)
    for a in doc["agents"]:
        a["body"] = AMIGO
    assert parse_scenario(doc).body_rule() is not None            # unset: true with bodies
    assert parse_scenario({**doc, "separate_bodies": False}).body_rule() is None
    assert parse_scenario({**doc, "agents": [{**a, "body": {}} for a in doc["agents"]]}).body_rule().bodies["a"] \
        == Body(AMIGO_FOOTPRINT)                                   # {} is the AmigoBot's, as in a lab file
    doc["agents"][1].pop("body")
    msg = _error(doc)
    assert "agents[1]" in msg and "no body" in msg and "'a'" in msg, msg
    msg = _error({**_doc(), "separate_bodies": True})
    assert "separate_bodies" in msg and "body" in msg, msg
    close = _doc(region=wide)
    close["agents"][1]["position"] = [-0.05, 0.0]
    for a in close["agents"]:
        a["body"] = AMIGO
    msg = _error(close)
    assert "a and b start with their bodies in contact" in msg, msg
    edge = _doc()
    edge["agents"][0]["position"] = [-0.49, 0.0]
    for a in edge["agents"]:
        a["body"] = {"radius": 0.05}
    assert "across the wall" in _error(edge) or "touching the wall" in _error(edge)
    bad = _doc(region=wide)
    bad["agents"][0]["body"] = {"radius": 0.1, "footprint": AMIGO["footprint"]}
    bad["agents"][1]["body"] = AMIGO
    assert "agents.0.body" in _error(bad) or "agents[0]" in _error(bad)
