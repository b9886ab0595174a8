"""covfleet analyze and compare on a recording the loopback lab makes in the test, and on the same
experiment simulated by the core and written as MCAP."""
from __future__ import annotations

import json
import logging
import math
import subprocess
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from common.wire.messages import CoverageSnapshot, RobotPose, decode
from common.runs import load_run
from services.recorder.analyze import analyze_run
from services.recorder.context import AnalysisError
from services.recorder.stats import gaps, path_length, percentile, stopped_time, summary_stats
from services.recorder.compare import compare_runs, final_position_error, match_robots
from services.cli import main as covfleet_main
from tests.bus_helpers import covfleet
from tests.run_helpers import sim_recording

pytestmark = pytest.mark.slow


def cli(capsys, *args: str) -> subprocess.CompletedProcess:
    """The `covfleet` command run in this process (the same main() the console script calls)."""
    capsys.readouterr()
    code = covfleet_main(list(args))
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(list(args), code, out, err)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> Path:
    return sim_recording(tmp_path_factory)


@pytest.fixture(scope="module")
def analysis(recording):
    return analyze_run(recording)


def test_recomputed_Ha_agrees_with_the_planners_snapshots(analysis):
    report, run, ctx, series = analysis
    ag = report["agreement"]
    full = [s for s in run.snapshots if s.robots and not any(c.held for c in s.robots)]
    assert ag["compared"] == len(run.snapshots) >= 50 and len(full) >= 40
    # The planner and analysis may pick poses one camera frame apart; H_a moves little in a frame.
    assert ag["Ha_abs_diff"]["median"] < 0.2, ag["Ha_abs_diff"]
    assert ag["Ha_abs_diff"]["p90"] < 1.0, ag["Ha_abs_diff"]
    assert ag["disagreements"] <= 0.1 * ag["compared"], ag["flagged"][:5]
    by_stamp = dict(zip(series.stamps, series.Ha))
    assert abs(by_stamp[full[-1].stamp] - full[-1].Ha) < 1.0
    assert report["coverage"]["Ha_final"] > report["coverage"]["Ha_initial"]
    # the recording carries its lab (issue 13), so the lab.toml beside it is not needed
    assert ctx.source.endswith("(covfleet.lab metadata)") and ctx.scheme == "awgv" and len(ctx.robots) == 3


def test_a_planner_that_reports_wrong_Ha_is_flagged(recording, analysis, tmp_path):
    """Rewrite a copy of the run with H_a raised by 7 points in some snapshots: analysis,
    which recomputes from the poses, must flag exactly those (and keep its own values)."""
    report, run, _, series = analysis
    already = {f["seq"] for f in report["agreement"]["flagged"]}
    candidates = [s.seq for s in run.snapshots if s.robots and not any(c.held for c in s.robots)
                  and s.seq not in already]
    tampered = set(candidates[5::9][:6])
    assert len(tampered) == 6
    copy = tmp_path / "tampered" / "run.mcap"
    copy.parent.mkdir()
    (copy.parent / "lab.toml").write_text((recording.parent / "lab.toml").read_text())

    def raise_Ha(channel, data: bytes) -> bytes:
        if channel.topic.endswith("/planner/cells"):
            snap = decode(channel.metadata["zenoh_encoding"], data)
            if snap.seq in tampered:
                return snap.model_copy(update={"Ha": snap.Ha + 7.0}).model_dump_json().encode()
        return data
    copy_messages(recording, copy, raise_Ha)
    rep2, _, _, series2 = analyze_run(copy)
    flagged = {f["seq"] for f in rep2["agreement"]["flagged"]}
    assert tampered <= flagged
    assert flagged - tampered <= already
    assert series2.Ha == series.Ha  # recomputed from poses: the planner's numbers do not leak in


def copy_messages(src_path: Path, dst_path: Path, edit=None) -> None:
    """A copy of a recording with its messages only (no metadata or attachments, as recordings
    were before they carried their lab); edit(channel, data) -> data rewrites a message on the way."""
    with open(src_path, "rb") as src, open(dst_path, "wb") as dst:
        reader = make_reader(src)
        summary = reader.get_summary()
        w = Writer(dst)
        w.start()
        sid = {k: w.register_schema(s.name, s.encoding, s.data) for k, s in summary.schemas.items()}
        cid = {k: w.register_channel(c.topic, c.message_encoding, sid.get(c.schema_id, 0), dict(c.metadata))
               for k, c in summary.channels.items()}
        for _, ch, m in reader.iter_messages(log_time_order=True):
            data = m.data if edit is None else edit(ch, m.data)
            w.add_message(cid[m.channel_id], m.log_time, data, m.publish_time, m.sequence)
        w.finish()


def test_per_robot_statistics_and_latency(analysis):
    report, run, ctx, _ = analysis
    assert set(report["robots"]) == {"r1", "r2", "r3"}
    for rid, r in report["robots"].items():
        assert r["poses"] == len(run.poses[rid]) > 50
        assert 5.0 < r["pose_rate_hz"] < 40.0       # the synthetic camera runs at 15 fps
        assert r["command_rate_hz"] > 3.0
        assert 0.0 <= r["distance_m"] < 20.0
        assert r["time_stopped_s"] >= 0.0 and set(r["stopped_by_reason_s"]) <= set(r["command_reasons"])
        assert r["command_reasons"].get("drive", 0) + r["command_reasons"].get("arrived", 0) > 0
        assert r["latency_pose_to_cmd_ms"]["count"] > 0
        # the loopback lab records the simulator's truth: the tracker's error is small, and the
        # distance from tracked poses is the true one within the tracking noise
        assert r["tracking_error_mm"]["count"] > 50 and r["tracking_error_mm"]["median"] < 20.0
        assert abs(r["distance_m"] - r["true_distance_m"]) < 0.1 + 0.2 * r["true_distance_m"]
    assert sum(r["distance_m"] for r in report["robots"].values()) > 0.05  # somebody moved
    for rid, traj in report["trajectories"].items():
        assert len(traj) == len(run.poses[rid]) and traj[-1][1:3] == report["robots"][rid]["end"]
        assert [p[0] for p in traj] == sorted(p[0] for p in traj)
    lat = report["latency_pose_to_cmd_ms"]
    assert 0.0 < lat["median"] <= lat["p99"] <= lat["max"] < 5000.0
    loop = report["loop"]
    assert loop["snapshots"] == len(run.snapshots)
    assert 80.0 < loop["interval_ms"]["median"] < 130.0   # T_s = 0.1 s on a busy machine
    assert loop["overruns"] >= 0 and loop["late_periods"] >= 0


def test_analyze_command_json_and_figures(recording, tmp_path, capsys):
    out = tmp_path / "analysis"
    res = cli(capsys, "analyze", str(recording), "--json", "--out", str(out))
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    assert doc["complete"] is True and doc["agreement"]["compared"] > 0
    for name in ("figure.png", "final.png", "coverage.png", "trajectories.png"):
        head = (out / name).read_bytes()[:8]
        assert head == b"\x89PNG\r\n\x1a\n", name
        assert str(out / name) in doc["figures"]
    assert json.loads((out / "analysis.json").read_text())["coverage"] == doc["coverage"]
    text = cli(capsys, "analyze", str(recording), "--every", "5")
    assert text.returncode == 0 and "H_a (recomputed from poses)" in text.stdout and "r3" in text.stdout


def test_analyze_accepts_an_unfinished_file_with_a_warning(recording, simulated, tmp_path, capsys, caplog):
    part = tmp_path / "run.mcap.part"
    data = recording.read_bytes()
    part.write_bytes(data[: len(data) // 2])
    (tmp_path / "lab.toml").write_text((recording.parent / "lab.toml").read_text())
    caplog.set_level(logging.WARNING)
    res = cli(capsys, "analyze", str(part), "--json", "--every", "4")
    assert res.returncode == 0, res.stderr
    assert "warning" in res.stderr and "unfinished MCAP file" in res.stderr and "salvaged" in res.stderr
    # said once: printed by the command, not also logged by the reader
    assert res.stderr.count("unfinished MCAP file") == 1, res.stderr
    assert not [r for r in caplog.records if "unfinished MCAP file" in r.getMessage()]
    doc = json.loads(res.stdout)
    assert doc["complete"] is False and doc["messages"] > 0 and doc["salvage_warning"]
    res = cli(capsys, "compare", str(part), str(simulated), "--json", "--every", "8")
    assert res.returncode == 0, res.stderr
    assert res.stderr.count("unfinished MCAP file") == 1 and f"covfleet compare: warning: {part}" in res.stderr
    assert not [r for r in caplog.records if "unfinished MCAP file" in r.getMessage()]
    assert json.loads(res.stdout)["complete"] == {"a": False, "b": True}


def test_analyze_and_compare_refuse_what_is_not_a_recording(recording, tmp_path, capsys):
    bogus = tmp_path / "run.mcap"
    bogus.write_text("name = 'a lab file, not a run'\n")
    # as a user runs it: a separate process, exit status 2, one line, no traceback
    res = subprocess.run(covfleet("analyze", str(bogus)), capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and res.stderr.strip() == (
        f"covfleet analyze: {bogus}: not an MCAP file (it starts with b\"name = '\", an MCAP file starts "
        f"with b'\\x89MCAP0\\r\\n')"), res.stderr
    for args in (["compare", str(recording), str(bogus)], ["analyze", str(tmp_path / "missing.mcap")]):
        res = cli(capsys, *args)
        assert res.returncode == 2, (args, res.stderr)
        assert "Traceback" not in res.stderr
        assert (str(bogus) in res.stderr and "not an MCAP file" in res.stderr) or "no such file" in res.stderr
    lonely = tmp_path / "elsewhere" / "copy.mcap"
    lonely.parent.mkdir()
    copy_messages(recording, lonely)  # no lab.toml beside it, no covfleet.lab metadata, no attachments
    res = cli(capsys, "analyze", str(lonely))
    assert res.returncode == 2 and "--config" in res.stderr and "Traceback" not in res.stderr
    with pytest.raises(AnalysisError, match="--config"):
        analyze_run(lonely)


def test_bad_every_and_tolerance_are_refused_by_both_commands_before_reading(tmp_path, capsys, simulated):
    missing = str(tmp_path / "not-read.mcap")  # refused on the option, so the file is never opened
    for args, needle in ((["analyze", missing, "--every", "0"], "--every 0: must be >= 1"),
                         (["analyze", missing, "--tolerance", "nan"], "--tolerance nan: must be >= 0"),
                         (["analyze", missing, "--tolerance", "-1"], "--tolerance -1.0: must be >= 0"),
                         (["compare", missing, missing, "--every", "-2"], "--every -2: must be >= 1")):
        res = cli(capsys, *args)
        assert res.returncode == 2 and needle in res.stderr and "Traceback" not in res.stderr, (args, res.stderr)
    with pytest.raises(AnalysisError, match="--every 0"):
        analyze_run(simulated, every=0)


def test_simulated_run_as_mcap_is_analysed_like_a_lab_run(simulated):
    with open(simulated, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values() if not c.topic.startswith("/")}
        view = {c.topic for c in summary.channels.values() if c.topic.startswith("/")}  # Foxglove's (test_view.py)
        assert {"/floor", "/tf", "/coverage", "/robots/r1/pose"} <= view
        for _, ch, m in reader.iter_messages(topics=sorted(topics)):
            assert summary.schemas[ch.schema_id].name == ch.metadata["zenoh_encoding"].split(";")[1]
            decode(ch.metadata["zenoh_encoding"], m.data)
    assert topics == {"covfleet/sim/planner/cells", *(f"covfleet/sim/robot/r{k}/pose" for k in (1, 2, 3))}
    run = load_run(simulated)
    assert len(run.snapshots) == len(run.poses["r1"]) and all(isinstance(p, RobotPose) for p in run.poses["r2"])
    report, _, ctx, series = analyze_run(simulated)
    assert ctx.source.endswith("(covfleet.lab metadata)")
    assert report["agreement"]["agree"] and report["agreement"]["Ha_abs_diff"]["max"] < 1e-6
    assert isinstance(run.snapshots[-1], CoverageSnapshot) and run.snapshots[-1].Ha == pytest.approx(series.Ha[-1])


def test_compare_lab_run_with_simulation_gives_a_finite_percentage(recording, simulated, tmp_path, capsys):
    comparison, a, b = compare_runs(recording, simulated, every=4)
    err = comparison["final_position_error"]
    assert comparison["pairs"] == [["r1", "r1"], ["r2", "r2"], ["r3", "r3"]] and comparison["same_region"]
    assert math.isfinite(err["mean_percent_of_diameter"]) and 0.0 <= err["mean_percent_of_diameter"] < 100.0
    assert err["diameter_m"] == pytest.approx(a[2].region().diameter)
    # by hand from the two reports' final positions
    ea, eb = a[0]["robots"], b[0]["robots"]
    mean = sum(math.dist(ea[i]["end"], eb[i]["end"]) for i in ("r1", "r2", "r3")) / 3
    assert err["mean_percent_of_diameter"] == pytest.approx(100 * mean / err["diameter_m"], abs=2e-3)
    same, _, _ = compare_runs(recording, recording, every=10)
    assert same["final_position_error"]["mean_percent_of_diameter"] == 0.0
    out = tmp_path / "cmp"
    res = cli(capsys, "compare", str(recording), str(simulated), "--out", str(out), "--every", "5")
    assert res.returncode == 0, res.stderr
    assert "% of the region's diameter" in res.stdout
    assert (out / "compare.png").read_bytes()[:4] == b"\x89PNG"
    assert math.isfinite(json.loads((out / "compare.json").read_text())["final_position_error"]["mean_m"])


def test_pure_helpers():
    assert percentile([1, 2, 3, 4], 50) == 2.5 and math.isnan(percentile([], 50))
    assert summary_stats([0.001, 0.003], 1e3)["mean"] == 2.0 and summary_stats([])["count"] == 0
    assert gaps([0, int(1e8), int(9e8), int(1e9)], 0.5, 0) == [(0.1, 0.8)]
    assert path_length([(0, 0), (3, 4), (3, 0)]) == 9.0

    class Cmd:
        def __init__(self, t, v, reason):
            self.stamp, self.v, self.omega, self.reason = int(t * 1e9), v, 0.0, reason

    cmds = [Cmd(0, 0, "no_pose"), Cmd(1, 0.2, "drive"), Cmd(2, 0, "arrived"), Cmd(2.5, 0, "arrived"), Cmd(10, 0, "x")]
    assert stopped_time(cmds, cap=1.0) == {"arrived": 1.5, "no_pose": 1.0}
    assert match_robots({"a": (0, 0), "b": (1, 1)}, {"b": (1, 1), "c": (0.1, 0)}) == [("b", "b"), ("a", "c")]
    e = final_position_error({"a": (0, 0)}, {"a": (0.3, 0.4)}, [("a", "a")], diameter=2.0)
    assert e["mean_m"] == 0.5 and e["mean_percent_of_diameter"] == 25.0
    with pytest.raises(AnalysisError):
        final_position_error({}, {}, [], diameter=1.0)


@pytest.mark.parametrize("name", ["study1_power.json", "study2_awgv.json", "study3_anisotropic.json"])
def test_simulated_runs_of_every_scheme_carry_what_analysis_needs(name, tmp_path):
    """Patterns and φ travel in the file's covfleet.lab metadata: recomputation matches the
    simulator exactly; without them (disks, φ ≡ 1) an anisotropic or weighted run disagrees."""
    from common.files.scenario import load_scenario, parse_scenario
    from services.coverage.commands import run_scenario
    from services.coverage.simrun import write_simulation_mcap

    repo = Path(__file__).resolve().parents[1]
    scenario = load_scenario(repo / "scenarios" / name)
    if scenario.scheme != "anisotropic":  # give the disk studies a non-uniform φ
        doc = scenario.model_dump(mode="json")
        doc["density"] = {"kind": "gaussian", "base": 0.2, "bumps": [{"mean": [0.3, 0.2], "sigma": 0.15, "weight": 3.0}]}
        scenario = parse_scenario(doc)
    result = run_scenario(scenario, steps=8)
    with_specs = write_simulation_mcap(result, tmp_path / "full.mcap", scenario=scenario)
    report, _, _, _ = analyze_run(with_specs, tolerance=0.01)
    assert report["agreement"]["agree"] and report["agreement"]["compared"] == result.steps + 1
    bare = write_simulation_mcap(result, tmp_path / "bare.mcap")  # no scenario: disks and φ ≡ 1
    report_bare, _, _, _ = analyze_run(bare, tolerance=0.01)
    assert not report_bare["agreement"]["agree"]


def test_covfleet_simulate_writes_its_run_as_mcap(tmp_path, capsys):
    repo = Path(__file__).resolve().parents[1]
    res = cli(capsys, "simulate", str(repo / "scenarios" / "lab_experiment.json"), "--out", str(tmp_path),
              "--steps", "5", "--no-figure")
    assert res.returncode == 0, res.stderr
    assert str(tmp_path / "run.mcap") in res.stdout
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    report, run, _, _ = analyze_run(tmp_path / "run.mcap")
    assert len(run.snapshots) == metrics["steps"] + 1
    assert [s.Ha for s in run.snapshots] == pytest.approx(metrics["per_step"]["Ha"])
    final = {p["id"]: p["position"] for p in metrics["final"]["poses"]}
    assert set(report["robots"]) == set(final)
    for rid, pos in final.items():
        assert report["robots"][rid]["end"] == pytest.approx(pos, abs=1e-4)


def test_malformed_messages_in_a_recording_are_counted_not_fatal(simulated, tmp_path):
    """The recorder keeps payloads as received, bad ones too: analysis skips and counts them."""
    copy = tmp_path / "run.mcap"
    with open(simulated, "rb") as src, open(copy, "wb") as dst:
        reader = make_reader(src)
        summary = reader.get_summary()
        md = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        w = Writer(dst)
        w.start()
        for name, values in md.items():
            w.add_metadata(name, values)
        sid = {k: w.register_schema(s.name, s.encoding, s.data) for k, s in summary.schemas.items()}
        cid = {k: w.register_channel(c.topic, c.message_encoding, sid.get(c.schema_id, 0), dict(c.metadata))
               for k, c in summary.channels.items()}
        pose_cid = next(v for k, v in cid.items() if summary.channels[k].topic.endswith("r1/pose"))
        odd = w.register_channel("covfleet/sim/robot/r1/pose", "application/octet-stream", 0,
                                 {"zenoh_key": "covfleet/sim/robot/r1/pose", "zenoh_encoding": "application/octet-stream"})
        for k, (_, ch, m) in enumerate(reader.iter_messages(log_time_order=True)):
            w.add_message(cid[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
            if k == 10:
                w.add_message(pose_cid, m.log_time, b'{"stamp": 1, "robot": "r1", "x": "NaN"', m.publish_time, 0)
                w.add_message(odd, m.log_time, b"\x00\x01\x02", m.publish_time, 0)
        w.finish()
    run = load_run(copy)
    assert run.undecodable == 2
    report, _, _, _ = analyze_run(copy)
    assert report["undecodable"] == 2 and report["agreement"]["agree"]
