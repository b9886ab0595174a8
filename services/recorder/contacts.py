"""`covfleet analyze`'s bodies section: the simulator's contacts and the closest approach between
every pair of robot bodies, from the true poses where the run recorded them (sim/truth), else
from the tracked poses. Floor frame, metres; a gap <= 0 is a contact."""
from __future__ import annotations

import math

from common.bodies import AMIGO_FOOTPRINT, Body, body_gap

SAMPLE_PERIOD = 0.1  # s between the instants compared (the poses come at 15-50 Hz)


def _series(run) -> tuple[str, list[tuple[int, dict[str, tuple[float, float, float]]]]]:
    from common.wire.messages import TruePoses

    truth = [(m.stamp, {p.robot: (p.x, p.y, p.theta) for p in m.poses}) for _, m in run.other
             if isinstance(m, TruePoses)]
    if truth:
        return "true poses", sorted(truth, key=lambda t: t[0])
    events = sorted((p.stamp, p.robot, (p.x, p.y, p.theta)) for ps in run.poses.values() for p in ps)
    out, latest = [], {}
    for stamp, rid, pose in events:
        latest[rid] = pose
        out.append((stamp, dict(latest)))
    return "tracked poses", out


def bodies_report(run, bodies: dict[str, Body] | None = None) -> dict:
    """{contacts, contact list, closest approach per pair and overall, source of the poses}."""
    from common.wire.messages import Contact

    series_source, series = _series(run)
    default = Body(AMIGO_FOOTPRINT)
    bodies = bodies or {}
    closest: dict[str, dict] = {}
    last = -math.inf
    for stamp, poses in series:
        if (stamp - last) / 1e9 < SAMPLE_PERIOD:
            continue
        last = stamp
        ids = sorted(poses)
        for k, a in enumerate(ids):
            ba = bodies.get(a, default)
            for b in ids[k + 1:]:
                bb = bodies.get(b, default)
                key = f"{a}-{b}"
                d_centres = math.dist(poses[a][:2], poses[b][:2])
                known = closest.get(key)
                if known is not None and d_centres - ba.reach - bb.reach >= known["gap_m"]:
                    continue  # cannot beat the pair's closest so far
                gap = body_gap(ba, poses[a], bb, poses[b])
                if known is None or gap < known["gap_m"]:
                    closest[key] = {"gap_m": round(gap, 4), "t_ns": stamp}
    events: dict[tuple, Contact] = {}
    for _, m in run.other:
        if isinstance(m, Contact):
            key = (m.a, m.b, m.started)
            if key not in events or m.duration >= events[key].duration:
                events[key] = m
    contacts = [{"a": c.a, "b": c.b, "x": round(c.x, 3), "y": round(c.y, 3), "depth_m": round(c.depth, 4),
                 "duration_s": round(c.duration, 3), "ended": c.ended} for c in events.values()]
    overall = min(closest.items(), key=lambda kv: kv[1]["gap_m"]) if closest else None
    return {"contacts": len(contacts), "contact_list": contacts[:200], "poses": series_source,
            "closest_approach_m": overall[1]["gap_m"] if overall else None,
            "closest_pair": overall[0] if overall else None,
            "closest_by_pair_m": {k: v["gap_m"] for k, v in sorted(closest.items())}}


def text_lines(rep: dict) -> list[str]:
    if rep["closest_approach_m"] is None:
        return [f"  bodies: contacts {rep['contacts']}, one robot (no pair to compare)"]
    return [f"  bodies ({rep['poses']}): contacts {rep['contacts']}, closest approach "
            f"{rep['closest_approach_m'] * 1000:.0f} mm ({rep['closest_pair']}); by pair (mm): "
            + ", ".join(f"{k} {v * 1000:.0f}" for k, v in rep["closest_by_pair_m"].items())]
