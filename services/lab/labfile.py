"""Writing lab files: a small TOML emitter for the shapes a lab file has, and the loopback
lab's generated lab file (the chapter's experiment on emulated robots and a synthetic camera)."""
from __future__ import annotations

import json
import math
import socket
from pathlib import Path
from typing import Any

from common.files.lab import EXPERIMENT_SENSING_RADIUS, EXPERIMENT_UNCERTAINTY, LabConfig, load_lab
from common.coverage.region import CHAPTER_REGION_VERTICES

# The experiment's floor region. The chapter prints neither it nor the start poses. On the
# studies' region (area 0.85 m²) three guaranteed disks of R - r = 0.268 m cannot lie inside
# their AWGV cells (that needs centres 2(R - r) + 2r = 0.6 m apart, and the region shrunk by
# 0.268 m is only 0.39 m across), yet the chapter's robots ended with S_i^g ⊂ G_i and
# H_a = 98.95 %. So the lab floor must be larger: we use the studies' polygon scaled by 1.6
# (area 2.18 m², diameter 2.07 m), on which that optimum exists.
EXPERIMENT_REGION_SCALE = 1.6
EXPERIMENT_REGION_VERTICES = [[round(x * EXPERIMENT_REGION_SCALE, 6), round(y * EXPERIMENT_REGION_SCALE, 6)]
                              for x, y in CHAPTER_REGION_VERTICES]
# Start poses (x m, y m, θ rad): the robots bunched so that H_a starts at 83.5 % (chapter: 83.70 %).
# The headings are the ones (on a 10° grid) that leave the most floor between the AmigoBot
# bodies: 0.12 m, beyond the collision guard's margins (positions alone set H_a).
EXPERIMENT_START = [(-0.277, -0.151, -0.524), (0.151, -0.252, 1.047), (-0.050, 0.202, -2.094)]

# The anisotropic run (chapter §2.4 on the lab's robots): a forward-looking footprint, an
# ellipse 0.9 m × 0.36 m whose centre is 0.3 m ahead of the robot, so turning a robot swings
# its footprint round it and the rotation law (27) matters as much as (26). The start poses
# are the experiment's positions spread by 1.2 about their centroid, so the AmigoBot bodies
# start 0.156 m apart (beyond the planner's clearance and the collision guard's margins), with
# headings that lay the footprints across each other, so every robot's ω_i is large
# (|ω_i| > 1.9 rad/s with the gain below) and H rises by turning. rotation_gain 20 makes one
# planner step (0.1 s) turn a robot by up to ~0.3 rad, comparable to how far it moves.
# The headings were chosen where the run's end is robust: a start that pointed the footprints
# into each other (-0.6, 2.0, -1.2 rad) ended 60-80° elsewhere for 1 mm and 0.3° of start noise,
# so no lab run could be expected to end where its simulation does (docs/anisotropic-lab.md).
# scenarios/lab_anisotropic.json simulates the same run, with the same bodies.
ANISOTROPIC_PATTERN = {"kind": "ellipse", "a": 0.45, "b": 0.18, "offset": [0.3, 0.0]}
ANISOTROPIC_ROTATION_GAIN = 20.0
ANISOTROPIC_START = [(-0.321, -0.168, -0.26), (0.193, -0.289, -2.62), (-0.048, 0.256, -2.09)]


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write {v!r} to TOML")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_toml(doc: dict[str, Any]) -> str:
    """TOML text of a lab document: top-level scalars, tables, and arrays of tables (one level deep)."""
    lines: list[str] = []
    tables = []
    for k, v in doc.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")

    def emit_table(name: str, table: dict, header: str) -> None:
        lines.append("")
        lines.append(header)
        sub = []
        for k, v in table.items():
            if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
                sub.append((k, v))
            else:
                lines.append(f"{k} = {_toml_value(v)}")
        for k, items in sub:
            for item in items:
                emit_table(f"{name}.{k}", item, f"[[{name}.{k}]]")

    for name, v in tables:
        if isinstance(v, dict):
            emit_table(name, v, f"[{name}]")
        else:
            for item in v:
                emit_table(name, item, f"[[{name}]]")
    return "\n".join(lines) + "\n"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_poses(n: int, scheme: str = "awgv") -> list[tuple[float, float, float]]:
    """The experiment's start poses for 3 robots (the anisotropic run's headings for that
    scheme); more robots (AmigoBot bodies) bunched about the centre, no two in contact and none
    across the wall; ValueError naming the number when the floor cannot hold that many."""
    first = ANISOTROPIC_START if scheme == "anisotropic" else EXPERIMENT_START
    if n <= len(first):
        return first[:n]
    from common.bodies import AMIGO_FOOTPRINT, Body, spread_start_poses
    from common.coverage.region import make_region

    body = Body(AMIGO_FOOTPRINT)
    return spread_start_poses(make_region(EXPERIMENT_REGION_VERTICES), [body] * n, first=first)


def write_sim_lab(out_dir: str | Path, *, robots: int = 3, name: str = "sim", scheme: str = "awgv",
                  router_port: int | None = None, sensing_radius: float = EXPERIMENT_SENSING_RADIUS,
                  uncertainty: float = EXPERIMENT_UNCERTAINTY, width: int = 1280, height: int = 720,
                  fps: float = 15.0, mode: str = "experiment", view: dict | None = None) -> tuple[Path, LabConfig]:
    """Write out_dir/lab.toml (+ camera.yaml) for the loopback lab and return (path, parsed lab).

    Everything listens and connects on 127.0.0.1 only (the router on `router_port`, default a
    free one), with scouting off; the robots' serial ports are pty symlinks in out_dir/tty
    that `covfleet sim` creates."""
    from services.tracker.synthetic import default_sim_tracker_setup

    if robots < 1:
        raise ValueError(f"robots: {robots} must be at least 1")
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{router_port or free_port()}"
    robot_list = [{"id": f"r{k + 1}", "marker": 10 + k, "port": str(out / "tty" / f"r{k + 1}"),
                   "sensing_radius": sensing_radius, "uncertainty": uncertainty} for k in range(robots)]
    # robots wear markers 10, 11, ...: past DICT_4X4_50's ids 0..49, the same 4x4 markers of a larger dictionary
    dictionary = "DICT_4X4_50" if 10 + robots <= 50 else "DICT_4X4_1000"
    tracker, _camera = default_sim_tracker_setup(EXPERIMENT_REGION_VERTICES, robot_list, out, width=width, height=height,
                                                 dictionary=dictionary)
    if scheme == "anisotropic":  # the disk problem otherwise: give the rotation law something to turn
        for r in robot_list:  # (after the camera check, which knows nothing of sensing)
            r.update(pattern=dict(ANISOTROPIC_PATTERN), rotation_gain=ANISOTROPIC_ROTATION_GAIN)
    tracker = {**tracker, "fps": fps}
    doc = {
        "name": name,
        "region": {"vertices": EXPERIMENT_REGION_VERTICES},
        "planner": {"scheme": scheme, "mode": mode},
        "bridge": {},
        "tracker": tracker,
        "network": {"mode": "client", "connect": [endpoint], "router_listen": [endpoint],
                    "multicast_scouting": False, "lease_ms": 3000},
        "sim": {"initial_poses": {r["id"]: list(p) for r, p in zip(robot_list, start_poses(robots, scheme))}},
        "recorder": {"directory": str(out)},
        "view": view or {},
        "trial": {"autostart": True, "name": "sim"},  # no one to type `covfleet trial start` here
        "robots": robot_list,
    }
    doc = {k: v for k, v in doc.items() if v != {}}
    path = out / "lab.toml"
    path.write_text("# Generated by `covfleet up --sim`: the loopback lab (127.0.0.1 only).\n" + dumps_toml(doc))
    return path, load_lab(path)
