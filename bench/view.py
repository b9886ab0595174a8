"""What the view costs: the tracker's camera frame (FrameTap.frame: scale + JPEG + CameraFrame
JSON) at several widths, and the SceneBuilder turning one planner step (3 and 8 robots, AWGV
cells) into a /floor SceneUpdate, on the loopback lab's rendered 1280x720 frames.

    .venv/bin/python bench/view.py [--repeat 20]

Times are medians over --repeat runs (ms, CPU of one thread); bytes are the JPEG and the JSON
payload on the bus. The frame cost is paid in the tap's own thread at camera_rate Hz (2 by
default), never in the frame loop; the scene cost in the view's worker and in the recorder's
writer thread, once per planner step.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time

from common.coverage.disk.cells import awgv_cells
from common.coverage.types import Agent
from common.wire.messages import CoverageSnapshot, RobotCell, RobotPose, encode
from common.coverage.region import make_region
from services.lab.labfile import EXPERIMENT_REGION_VERTICES, start_poses, write_sim_lab
from common.wire.rings import polygon_rings
from services.tracker.frames import FrameTap
from services.tracker.synthetic import SyntheticCamera
from services.view.codec import encode_view
from services.view.labinfo import lab_info
from services.view.scene import SceneBuilder

T0 = 1_797_000_000_000_000_000  # ns: stamps must lie in the wire's window


def median_ms(fn, repeat: int) -> float:
    out = []
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        out.append((time.process_time() - t0) * 1e3)
    return statistics.median(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        print(f"{'camera frame':<28}{'ms':>8}{'JPEG kB':>10}{'JSON kB':>10}")
        _, lab = write_sim_lab(d, robots=3)
        cam = SyntheticCamera(lab)
        image = cam.render({r.id: p for r, p in zip(lab.robots, start_poses(3))})
        for width in (0, 800, 640, 320):
            tap = FrameTap(lambda f: None, rate=0, width=width, quality=80, intrinsics=(cam.intrinsics[0], cam.intrinsics[1]))
            frame = tap.frame(image, T0, 1, None, None)
            ms = median_ms(lambda: encode(tap.frame(image, T0, 1, None, None)), args.repeat)
            label = f"width {width or image.shape[1]} px" + (" (width 0)" if not width else "")
            print(f"{label:<28}{ms:>8.2f}{len(frame.jpeg) / 1e3:>10.1f}"
                  f"{len(encode(frame)) / 1e3:>10.1f}")
        print(f"\n{'planner step -> /floor':<28}{'ms':>8}{'bytes':>10}")
        for n in (3, 8):
            _, lab = write_sim_lab(d, robots=n)
            region = make_region(EXPERIMENT_REGION_VERTICES)
            agents = [Agent(id=r.id, position=p[:2], sensing_radius=r.sensing_radius, uncertainty=r.uncertainty)
                      for r, p in zip(lab.robots, start_poses(n))]
            cells = awgv_cells(region, agents)
            snap = CoverageSnapshot(stamp=T0, seq=1, scheme="awgv", H=1.0, Hr=50.0, Ha=90.0, step_duration=0.01,
                                    robots=[RobotCell(robot=a.id, cell=polygon_rings(c), x=a.position[0],
                                                      y=a.position[1], guaranteed_radius=a.guaranteed_radius)
                                            for a, c in zip(agents, cells)])
            builder = SceneBuilder(lab_info(lab))
            for k, a in enumerate(agents):
                builder.feed("", RobotPose(stamp=T0, seq=1, robot=a.id, x=a.position[0], y=a.position[1], theta=0.0,
                                           uncertainty=a.uncertainty, marker=10 + k), T0)
            ms = median_ms(lambda: [encode_view(m) for _, m in builder.feed("", snap, T0 + 2)], args.repeat)
            size = len(encode_view(builder.floor(T0 + 2)))
            print(f"{f'{n} robots (AWGV cells)':<28}{ms:>8.2f}{size:>10d}")


if __name__ == "__main__":
    main()
