"""The anisotropic scheme on robots (issue 17), end to end on the loopback lab: every service its
own process on 127.0.0.1, emulated AmigoBots on ptys, the synthetic camera, the recorder.

One 3-robot run of `covfleet up --sim --scheme anisotropic`'s lab (forward-footprint patterns,
start headings that lay the footprints across each other, AmigoBot bodies) is shared by the file. After it has
converged the planner is stopped (so no valid target is left) and pose targets with a bad
heading are sent to a bridge over Zenoh, with one good pose target as the control; then the lab
is stopped and everything is checked from the recorded MCAP, the bridges' status queryables,
`covfleet simulate` and `covfleet compare` run as commands. The simulation is of
scenarios/lab_anisotropic.json, which has the lab's bodies: its steps follow the planner's step
rules, the bodies' separation included (common.coverage.planning.BodyRule).
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from common.angles import wrap_angle
from common.wire.keys import cmd_key, pose_key, status_key, target_key
from common.wire.messages import RobotPose, Target, TruePoses, WheelCommand, encoding_of, now_ns
from common.bodies import BODY_CLEARANCE, BodySpec
from common.files.scenario import parse_scenario
from services.lab.labfile import ANISOTROPIC_PATTERN, ANISOTROPIC_ROTATION_GAIN, ANISOTROPIC_START
from tests.cli_helpers import covfleet_in_process

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

LAB = "hdg"
REPO = Path(__file__).resolve().parents[1]
CONTROL_SEQ = 10**9   # seq of the test's own good target (the planner's seqs stay far below)


def bad_heading_targets(x: float, y: float) -> list[tuple[str, bytes]]:
    """Pose targets for r1 at its own position whose heading part is unusable."""
    now = now_ns()
    body = {"stamp": now, "seq": CONTROL_SEQ, "robot": "r1", "x": x, "y": y, "valid_until": now + 5 * 10**9,
            "heading": 0.5, "heading_tolerance": 0.035}
    text = json.dumps(body)
    out = []
    for label, field, literal in (("NaN heading", "heading", "NaN"), ("infinite heading", "heading", "Infinity"),
                                  ("-infinite heading", "heading", "-Infinity"), ("overflowing heading", "heading", "1e999"),
                                  ("NaN tolerance", "heading_tolerance", "NaN"),
                                  ("zero tolerance", "heading_tolerance", "0.0"),
                                  ("negative tolerance", "heading_tolerance", "-0.1"),
                                  ("infinite tolerance", "heading_tolerance", "Infinity")):
        out.append((label, text.replace(f'"{field}": {body[field]}', f'"{field}": {literal}').encode()))
    out.append(("heading without tolerance", json.dumps({k: v for k, v in body.items()
                                                         if k != "heading_tolerance"}).encode()))
    for label, payload in out:
        assert payload != text.encode(), label
    return out


def bridge_status(bus, robot: str) -> dict[str, int]:
    answers = bus.query_status(status_key(LAB, "bridge", robot), timeout=2.0)
    assert answers, f"bridge {robot} does not answer its status query"
    return dict(answers[0].counters)


def _at_most(seconds: float, done) -> None:
    """Wait until done() holds or `seconds` s have passed (then the test's own checks judge)."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and not done():
        time.sleep(0.05)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from services.lab.up import LoopbackLab

    out = tmp_path_factory.mktemp("heading")
    result: dict = {"out": out}
    with LoopbackLab(out, robots=3, lab_name=LAB, scheme="anisotropic") as lab:
        result["converged"] = lab.run(150, settle=1.5)
        result["lab"] = lab.lab
        bus = lab.monitor.bus
        cmds: list[WheelCommand] = []  # r1's bridge's commands, as they come
        bus.subscribe(cmd_key(LAB, "r1"), WheelCommand, lambda m, _k: cmds.append(m))
        lab.fleet.stop(["planner"])
        # the last target goes stale (0.9 s): from here nothing valid drives r1. Each wait below
        # ends at its old fixed time at the latest, sooner once what it waits for is seen
        t_stopped = now_ns()
        _at_most(1.5, lambda: any(c.stamp > t_stopped and c.reason == "stale_target" for c in cmds[-5:]))
        before = bridge_status(bus, "r1")
        seen: list[RobotPose] = []  # r1 as the tracker sees it: what its bridge acts on
        bus.subscribe(pose_key(LAB, "r1"), RobotPose, lambda m, _k: seen.append(m))
        deadline = time.monotonic() + 5
        while not seen and time.monotonic() < deadline:
            time.sleep(0.05)
        r1 = seen[-1]
        pub = bus.publisher(target_key(LAB, "r1"), Target)
        t_bad = now_ns()
        sent = bad_heading_targets(r1.x, r1.y)
        for _ in range(2):
            for _label, payload in sent:
                pub.put_raw(payload, encoding_of(Target))
                time.sleep(0.01)
        result["bad_sent"] = 2 * len(sent)
        result["t_bad"] = t_bad
        # every bad one dropped (an accepted one never counts: then the full second), and a
        # command since the last of them
        t_sent = now_ns()
        def all_dropped() -> bool:  # no reply in time is "not yet", not a failure: the wait just goes on
            got = bus.query_status(status_key(LAB, "bridge", "r1"), timeout=0.5)
            return bool(got) and got[0].counters.get("target_dropped_schema", 0) - before.get(
                "target_dropped_schema", 0) >= result["bad_sent"]
        _at_most(1.0, lambda: any(c.stamp > t_sent for c in cmds[-3:]) and all_dropped())
        # the control: the same pose target with a good heading is taken, at the robot's own pose
        t_good = now_ns()
        pub.put(Target(stamp=t_good, seq=CONTROL_SEQ, robot="r1", x=r1.x, y=r1.y, valid_until=t_good + 3 * 10**9,
                       heading=wrap_angle(r1.theta), heading_tolerance=0.2))
        # "arrived" for it, and past the window the test judges (0.9 target_timeout)
        window = 0.9 * lab.lab.bridge.target_timeout
        _at_most(1.0, lambda: now_ns() > t_good + window * 1e9 and any(
            c.target_seq == CONTROL_SEQ and c.reason == "arrived" for c in cmds[-10:]))
        result["t_good"] = t_good
        result["status_before"], result["status_after"] = before, bridge_status(bus, "r1")
        result["bridge_log"] = (out / "logs" / "bridge-r1.log").read_text(errors="replace")
    result["summary"] = lab.summary
    from common.runs import load_run

    result["record"] = load_run(out / "run.mcap")
    return result


@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> Path:
    """`covfleet simulate scenarios/lab_anisotropic.json`: the same run under the ideal laws, with
    the same robot bodies kept apart by the planner's own rule (BodyRule); its run.mcap."""
    out = tmp_path_factory.mktemp("heading-sim")
    # in this process (tests/cli_helpers): the same main() as the installed command, without an
    # interpreter's start-up and imports per call
    res = covfleet_in_process("simulate", str(REPO / "scenarios" / "lab_anisotropic.json"), "--out", str(out),
                              "--no-figure", timeout=120)
    assert res.returncode == 0, res.stderr
    return out / "run.mcap"


def _truths(record) -> list[TruePoses]:
    return [m for _rec, m in record.other if isinstance(m, TruePoses)]


def _planner_targets(record) -> dict[str, Target]:
    last: dict[str, Target] = {}
    for _rec, m in record.other:
        if isinstance(m, Target) and m.seq != CONTROL_SEQ:
            last[m.robot] = m
    return last


def _true_at(truths: list[TruePoses], stamp: int) -> dict:
    """The simulator's true poses at the last truth message at or before `stamp` (ns)."""
    chosen = truths[0]
    for t in truths:
        if t.stamp <= stamp:
            chosen = t
    return {p.robot: p for p in chosen.poses}


def test_the_lab_file_and_the_scenario_are_the_same_anisotropic_run(run):
    lab = run["lab"]
    scenario = json.loads((REPO / "scenarios" / "lab_anisotropic.json").read_text())
    assert scenario["scheme"] == "anisotropic" == lab.planner.scheme
    assert [list(v) for v in lab.region.vertices] == scenario["region"]
    assert scenario["dt"] == lab.planner.step  # one simulated step = one planning round
    for robot, agent, start in zip(lab.robots, scenario["agents"], ANISOTROPIC_START):
        assert robot.pattern.model_dump(mode="json") == agent["pattern"] == ANISOTROPIC_PATTERN
        assert robot.rotation_gain == agent["rotation_gain"] == ANISOTROPIC_ROTATION_GAIN
        assert robot.uncertainty == agent["uncertainty"]
        assert tuple(lab.sim.initial_poses[robot.id]) == (*agent["position"], agent["heading"]) == start
        assert robot.body.body() == BodySpec.model_validate(agent["body"]).body()  # the same footprints
    # the planner keeps its targets apart by the bodies, and the simulation its steps, by one rule
    assert lab.planner.separate_bodies is True and scenario["separate_bodies"] is True
    rule = parse_scenario(scenario).body_rule()
    assert rule is not None and rule.clearance == BODY_CLEARANCE


def _rounds(lab, record) -> list[tuple[dict, dict, dict]]:
    """Every planning round in which every robot was active, in order: the poses the planner
    planned it from (each robot's recorded pose whose x, y are the ones in that round's first
    coverage snapshot), the heading each robot had last been sent before it, and its targets."""
    ids = [r.id for r in lab.robots]
    previous, starts = 0, {}
    for snap in record.snapshots:
        if snap.plan_round != previous:
            previous = snap.plan_round
            if {c.robot for c in snap.robots if not c.held} == set(ids):
                starts[snap.plan_round] = snap
    assert starts, "no round had every robot active"
    round_of = {s.seq: s.plan_round for s in record.snapshots}
    sent_before: dict[int, dict[str, float]] = {}
    sent: dict[str, float] = {}
    targets: dict[int, dict[str, Target]] = {}
    for _rec, m in record.other:
        if not isinstance(m, Target) or m.heading is None or m.seq == CONTROL_SEQ:
            continue
        r = round_of.get(m.seq)
        if r is None:
            continue
        if r not in targets:
            sent_before[r] = dict(sent)
        targets.setdefault(r, {}).setdefault(m.robot, m)
        sent[m.robot] = m.heading
    out = []
    for r, start in sorted(starts.items()):
        cells = {c.robot: c for c in start.robots}
        poses = {}
        for i in ids:
            same = [p for p in record.poses[i] if p.x == cells[i].x and p.y == cells[i].y]
            assert same, f"round {r}, {i}: no recorded pose at the snapshot's ({cells[i].x}, {cells[i].y})"
            poses[i] = ([p for p in same if p.stamp <= start.stamp] or same)[-1]
        assert set(targets.get(r, {})) == set(ids), (r, targets.get(r))
        out.append((poses, sent_before[r], targets[r]))
    return out


def test_coverage_rises_and_every_robot_turns_the_way_its_rotation_law_says(run, simulated):
    from common.coverage.laws import coverage_step
    from common.coverage.planning import (BodyRule, PlanSettings, heading_targets, law_targets,
                                          reference_headings)
    from common.runs import load_run
    from common.files.agents import build_agent

    s = run["summary"]
    assert run["converged"], s
    assert s["Hr_final"] > s["Hr_initial"] + 8 and s["Ha_final"] > s["Ha_initial"] + 20, s
    assert s["exit_codes"]["planner"] == 0 and all(c == 0 for c in s["exit_codes"].values()), s
    lab, record = run["lab"], run["record"]
    # every placed pattern in its own W_i at the end, where the planner last placed it (its last
    # targets' points and headings: what the laws converged to), by the summary's own check.
    # At the tracked end the summary may find a sliver outside: the robots stop within d_t and
    # the heading tolerance of their targets (one loaded run here: r3 0.6° off its target
    # heading, 0.028 % of its pattern outside W_i against the check's 0.01 %, H_a 99.991 %; at
    # its targets 0.0 % and H_a 100 %), so there H_a only has to be all but full
    from services.lab.summary import guaranteed_disks_inside_cells

    final = [snap for snap in record.snapshots if snap.robots and not any(c.held for c in snap.robots)][-1]
    placed = _planner_targets(record)
    at_targets = final.model_copy(update={"robots": [c.model_copy(update={"x": placed[c.robot].x, "y": placed[c.robot].y})
                                                     for c in final.robots]})
    inside = guaranteed_disks_inside_cells(lab, at_targets, {i: t.heading for i, t in placed.items()})
    assert all(inside.values()), (inside, s)
    assert s["Ha_final"] >= 99.9, s
    ids = [r.id for r in lab.robots]
    region = lab.region_polygon()
    settings = PlanSettings(step=lab.planner.step, tolerance=lab.planner.target_tolerance)
    # the first round: each robot's target heading is its rotation law's turn from where it stood
    # when the planner planned it (law (27), capped at max_rotation; a robot still turning to the
    # heading it was sent is planned from that one, `reference_headings`), and its point the law's
    # step (26) moved apart by the bodies' rule, the one `covfleet simulate` applies: the
    # documented step rules, recomputed here from the recorded poses
    rounds = _rounds(lab, record)
    poses, sent, first_target = rounds[0]

    def laws_at(poses, headings):
        return coverage_step("anisotropic", region, [build_agent(lab.robot(i), "anisotropic", (poses[i].x, poses[i].y),
                                                                 headings[i]) for i in ids])

    def heading_law(poses, sent):
        ref = reference_headings({i: poses[i].theta for i in ids}, sent, settings.heading_tolerance)
        omega = laws_at(poses, ref).omega
        return omega, heading_targets(np.array([ref[i] for i in ids]), omega, settings)
    u = laws_at(poses, {i: poses[i].theta for i in ids}).u
    omega, law = heading_law(poses, sent)
    points = law_targets(region, np.array([(poses[i].x, poses[i].y) for i in ids]), u,
                         np.array([lab.robot(i).uncertainty for i in ids]), settings)
    rule = BodyRule({r.id: r.body.body() for r in lab.robots}, {r.id: r.uncertainty for r in lab.robots})
    apart, _limited = rule.apply(region, "anisotropic", dict(zip(ids, points)), dict(zip(ids, map(float, law))))
    for i, w, h in zip(ids, omega, law):
        assert abs(w) > 0.5, f"{i}: ω = {w:.3f} rad/s at the start; the start headings should matter"
        assert abs(wrap_angle(first_target[i].heading - h)) < math.radians(2), (i, first_target[i], h)
        assert math.dist((first_target[i].x, first_target[i].y), apart[i]) < 1e-6, (i, first_target[i], apart[i])
    # every later round too: each target heading is the rotation law's turn from the poses the
    # planner planned that round from (the round after a robot's turn ends is planned from where
    # the turn left it, so the run's path, and the direction of a whole run's turn, can differ
    # from the ideal simulation's on a loaded machine; the law may not)
    assert len(rounds) >= 3, len(rounds)
    for k, (poses_k, sent_k, targets_k) in enumerate(rounds):
        _omega, law_k = heading_law(poses_k, sent_k)
        for i, h in zip(ids, law_k):
            assert abs(wrap_angle(targets_k[i].heading - h)) < math.radians(2), (k, i, targets_k[i], h)
    # over the run: the rotation law turns every robot (some target heading of its, each the
    # law's as checked above, 5° or more from its true start heading; the robots reach their
    # targets: test_final_true_headings...), and the fleet ends as well placed as the ideal laws
    # (covfleet simulate) place it. Not the start-to-end turn: on the plateau of equal H_r the
    # run ends on, a robot can be turned one way and back (one loaded run here: r2's targets
    # -138°, then -147°, -156°, ending at -154.8° from -150.1°: 4.8° net)
    truths = _truths(record)
    start = {p.robot: p for p in truths[0].poses}
    for i in ids:
        told = [abs(math.degrees(wrap_angle(t[i].heading - start[i].theta))) for _p, _s, t in rounds]
        assert max(told) >= 5.0, f"{i}: its targets' headings at most {max(told):.1f}° from its start"
    sim_final = load_run(simulated).snapshots[-1]
    assert s["Hr_final"] >= sim_final.Hr - 0.5, (s["Hr_final"], sim_final.Hr)
    # the summary and the figure show it: the start (the truth's), and an end within 10° of the
    # last target (test_final_true_headings... checks the truth's end the same way)
    for i in ids:
        h = s["headings_deg"][i]
        assert h["target"] is not None and abs(wrap_angle(math.radians(h["end"] - h["target"]))) <= math.radians(10), \
            s["headings_deg"]
        assert abs(wrap_angle(math.radians(h["start"]) - start[i].theta)) <= math.radians(2), (s["headings_deg"], start)
    assert (run["out"] / "figure.png").stat().st_size > 10_000


def test_final_true_headings_are_within_10_degrees_of_the_planners_last_targets(run):
    targets = _planner_targets(run["record"])
    end = _true_at(_truths(run["record"]), run["t_bad"])
    assert set(targets) == set(end) == {"r1", "r2", "r3"}
    errors = {i: abs(math.degrees(wrap_angle(end[i].theta - t.heading))) for i, t in targets.items()}
    assert all(t.heading_tolerance == pytest.approx(0.035) for t in targets.values())
    assert max(errors.values()) <= 10.0, errors
    # and the points: within the planner's d_t
    assert max(math.hypot(end[i].x - t.x, end[i].y - t.y) for i, t in targets.items()) <= 0.02


def test_covfleet_compare_with_covfleet_simulate_reports_heading_and_position_error(run, simulated):
    res = covfleet_in_process("compare", str(run["out"] / "run.mcap"), str(simulated), "--json", "--every", "4",
                              timeout=300)
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    heading, position = doc["final_heading_error"], doc["final_position_error"]
    assert set(heading["per_robot_deg"]) == {"r1", "r2", "r3"}
    # what compare measures: each robot's last recorded heading in the one run against the
    # other's, wrapped (by hand here from both recordings; the robots stand still at the end)
    from common.runs import load_run

    sim = load_run(simulated)
    for i, deg in heading["per_robot_deg"].items():
        by_hand = abs(math.degrees(wrap_angle(run["record"].poses[i][-1].theta - sim.poses[i][-1].theta)))
        assert deg == pytest.approx(by_hand, abs=0.5), (i, deg, by_hand)
    values = list(heading["per_robot_deg"].values())
    assert heading["max_deg"] == max(values) and heading["mean_deg"] == pytest.approx(sum(values) / 3, abs=2e-3)
    # not bounded: the laws end on a plateau of equal H_r where the final headings may differ
    # (28.7° for r2 in one loaded run here at the same optimum, H_r 35.025 % in both; the
    # rounds after the first start from wherever the last turn left each robot, within d_t and
    # the heading tolerance: docs/anisotropic-lab.md). The promise is the optimum: the lab's final
    # H_r, recomputed from its poses by compare, as high as the ideal simulation's
    print(f"\ncompare: final-heading error {heading}, final H_r {doc['Hr_final']}")
    assert doc["Hr_final"]["a"] >= doc["Hr_final"]["b"] - 0.5, doc["Hr_final"]
    assert position["mean_percent_of_diameter"] <= 9.27, position   # the chapter's experiment vs simulation
    # the text report says it too
    res = covfleet_in_process("compare", str(run["out"] / "run.mcap"), str(simulated), "--every", "8", timeout=300)
    assert res.returncode == 0 and "final-heading error: mean" in res.stdout, res.stdout + res.stderr
    assert "final H_r: A " in res.stdout, res.stdout


def test_pose_targets_with_a_bad_heading_are_refused_at_the_bridge_and_counted(run):
    before, after = run["status_before"], run["status_after"]
    dropped = after.get("target_dropped_schema", 0) - before.get("target_dropped_schema", 0)
    assert dropped == run["bad_sent"], (before, after)
    # the control was taken: one more target received than the garbage
    assert after["targets"] - before["targets"] == 1, (before, after)
    # logged once, naming the field and the value
    log = run["bridge_log"]
    assert "dropped schema message #1" in log and "#2 " not in log
    assert "heading = nan" in log or "heading = inf" in log, log[-2000:]
    # never a motion: between the garbage and the control, only stops
    cmds = [c for c in run["record"].commands["r1"] if run["t_bad"] <= c.stamp < run["t_good"]]
    assert cmds and all(c.v == 0.0 and c.omega == 0.0 for c in cmds), cmds[:3]
    assert {c.reason for c in cmds} <= {"stale_target", "stale_pose", "keepalive"}, {c.reason for c in cmds}
    # the good pose target at the robot's own pose: "arrived", nothing else
    stale = int(0.9 * run["lab"].bridge.target_timeout * 1e9)  # until it goes stale
    good = [c for c in run["record"].commands["r1"]
            if run["t_good"] <= c.stamp < run["t_good"] + stale and c.target_seq == CONTROL_SEQ]
    # (a safety stop for a pose the loaded machine delivered late may come between)
    assert good and "arrived" in {c.reason for c in good}, {c.reason for c in good}
    assert {c.reason for c in good} <= {"arrived", "stale_pose", "keepalive"} and all(
        c.v == 0.0 and c.omega == 0.0 for c in good), {c.reason for c in good}
