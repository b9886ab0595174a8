"""A simulated run written as MCAP with the same models and channels the lab's recorder writes,
so `covfleet analyze` and `covfleet compare` treat a `covfleet simulate` run like a lab run.

Per step k of a common.coverage.simulate.SimulationResult, on a simulated clock
stamp_k = start_ns + k·dt (ns), start_ns by default the wire's first valid stamp
(2000-01-01T00:00Z: a simulated clock, deterministic, and inside every message's stamp window):
- one RobotPose per agent on `covfleet/<lab>/robot/<id>/pose` (floor frame, m, rad;
  uncertainty = r_i, seq = k);
- one CoverageSnapshot on `covfleet/<lab>/planner/cells` (cells when the result kept them,
  H, H_r, H_a of that step; plan_round = k).
Channels carry {"zenoh_key", "zenoh_encoding"} metadata and the model's JSON schema, as the
recorder's do; log_time = publish_time = the stamp. A `covfleet.lab` metadata record holds the
region, the robots' radii, the scheme and dt, so analysis needs no lab file.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

from common.wire.keys import cells_key, check_id, pose_key
from common.wire.messages import STAMP_MIN, CoverageSnapshot, RobotCell, RobotPose, encode, encoding_of

LIBRARY = "covfleet-simulate"
SIM_START_NS = STAMP_MIN


def lab_info(result, *, scenario=None, pose_timeout: float | None = None) -> dict:
    """The `covfleet.lab` metadata document of a SimulationResult (see services.recorder.context.RunContext.to_json).

    With the common.files.scenario.Scenario it came from, the density φ and each agent's sensing
    pattern spec are included too, so analysis recomputes with the same φ and patterns. A run
    simulated with bodies names each robot's footprint (`body`, as a lab's recorder does)."""
    verts = [(float(x), float(y)) for x, y in result.region.polygon.exterior.coords[:-1]]
    specs = {a.id: a for a in scenario.agents} if scenario is not None else {}
    robots = []
    for a in result.agents:
        entry = {"id": a.id, "sensing_radius": float(a.sensing_radius), "uncertainty": float(a.uncertainty)}
        spec = specs.get(a.id)
        if spec is not None and spec.pattern is not None and result.scheme == "anisotropic":
            entry["pattern"] = spec.pattern.model_dump(mode="json")
        bodies = getattr(result, "bodies", None)
        if bodies is not None and a.id in bodies.bodies:
            entry["body"] = [list(v) for v in bodies.bodies[a.id].vertices]
        robots.append(entry)
    doc = {"region": [list(v) for v in verts], "robots": robots,
           "scheme": result.scheme, "period": float(result.dt),
           # a simulated pose is fresh for exactly one step (plus slack for rounding)
           "pose_timeout": float(pose_timeout if pose_timeout is not None else 1.5 * result.dt)}
    if scenario is not None:
        doc["density"] = scenario.density.model_dump(mode="json")
    return doc


def write_simulation_mcap(result, path: str | Path, *, scenario=None, lab: str = "sim",
                          start_ns: int = SIM_START_NS, source: str = "", compression: str = "zstd") -> Path:
    """Write `result` to `path` as a finished MCAP run (see the module docstring); returns the path.

    `scenario` (the common.files.scenario.Scenario simulated) adds φ and the sensing patterns to the
    file's `covfleet.lab` metadata."""
    check_id(lab, "lab name")
    ids = [check_id(str(a.id), "agent id") for a in result.agents]
    if not result.dt > 0:
        raise ValueError(f"result.dt {result.dt!r}: must be > 0 s")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cells_by_step = dict(zip(result.state_steps, result.states))
    guaranteed = [max(0.0, float(a.sensing_radius) - (float(a.uncertainty) if result.scheme == "awgv" else 0.0))
                  for a in result.agents]
    tmp = path.with_name(path.name + ".part")
    try:
        _write(tmp, result, compression, cells_by_step, guaranteed, ids, lab, scenario, source, start_ns)
    except BaseException:
        tmp.unlink(missing_ok=True)  # no half file left behind to pass for a run
        raise
    tmp.replace(path)
    return path


def _write(tmp, result, compression, cells_by_step, guaranteed, ids, lab, scenario, source, start_ns) -> None:
    from common.runs import RunWriter
    from common.wire.rings import polygon_rings

    with open(tmp, "wb") as f:
        writer = RunWriter(f, library=LIBRARY, compression=compression)
        writer.add_metadata("covfleet.lab", {"json": json.dumps(lab_info(result, scenario=scenario))})
        writer.add_metadata("covfleet.recording", {"lab": lab, "source": source or "covfleet simulate",
                                                   "simulated": "true", "start_ns": str(start_ns)})
        if source and Path(source).is_file():  # the run's "lab file": the scenario, byte for byte
            writer.writer.add_attachment(create_time=start_ns, log_time=start_ns, name=Path(source).name,
                                         media_type="application/json", data=Path(source).read_bytes())
        from services.view.record import ViewUnavailable, view_deriver
        try:
            derive = view_deriver(lab_info(result, scenario=scenario), extra="analysis")  # the Foxglove view channels
        except ViewUnavailable as exc:  # the run itself is written all the same
            logging.getLogger("covfleet.simulate").warning("%s", exc)
            derive = None
        pose_channels = [writer.channel(pose_key(lab, i), encoding_of(RobotPose)) for i in ids]
        cells_channel = writer.channel(cells_key(lab), encoding_of(CoverageSnapshot))
        topics = {cid: key for (key, _), cid in writer.channels.items()}

        def put(cid: int, message, stamp: int) -> None:
            data = encode(message)
            writer.write(cid, data, log_time=stamp, publish_time=stamp)
            if derive is not None:
                derive(writer.writer, topics[cid], encoding_of(message), data, stamp)

        dt_ns = result.dt * 1e9
        for k in range(len(result.times)):
            stamp = int(start_ns + round(k * dt_ns))
            for n, (rid, a) in enumerate(zip(ids, result.agents)):
                x, y, theta = (float(v) for v in result.poses[k, n])
                put(pose_channels[n], RobotPose(stamp=stamp, seq=k, robot=rid, x=x, y=y, theta=theta,
                                                uncertainty=float(a.uncertainty), marker=n), stamp)
            state = cells_by_step.get(k)
            robots = [RobotCell(robot=rid, cell=polygon_rings(state.cells[n]) if state is not None else [],
                                x=float(result.poses[k, n, 0]), y=float(result.poses[k, n, 1]),
                                guaranteed_radius=guaranteed[n])
                      for n, rid in enumerate(ids)]
            last = k == len(result.times) - 1
            put(cells_channel, CoverageSnapshot(stamp=stamp, seq=k, scheme=result.scheme, robots=robots,
                                                H=float(result.H[k]), Hr=float(result.Hr[k]), Ha=float(result.Ha[k]),
                                                step_duration=0.0, plan_round=k,
                                                converged=bool(last and result.converged)), stamp)
        writer.finish()
