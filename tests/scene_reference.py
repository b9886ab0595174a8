"""The /floor scene as services.view.scene built it in the tenth round (every primitive, point
and colour made anew for each scene, each cell triangulated alone), kept as the reference the
builder must equal byte for byte (tests/test_view_scene.py).

ReferenceSceneBuilder keeps SceneBuilder's state handling (feed, trails, snapshots) and only
builds the floor the old way."""
from __future__ import annotations

import numpy as np
import shapely
from foxglove import messages as fg
from shapely.geometry import Polygon

from services.view.scene import (FLOOR, PALETTE, ROBOT_RADIUS, STOP_REASONS, SceneBuilder, _pose, _rgba, _Robot, circle,
                                 colour, robot_frame, timestamp)


def triangles(pieces) -> list[tuple[float, float]]:
    """The cell's area as a flat list of triangle vertices: each piece triangulated alone."""
    out: list[tuple[float, float]] = []
    for piece in pieces:
        poly = Polygon(np.asarray(piece.exterior, dtype=float), [np.asarray(h, dtype=float) for h in piece.holes])
        if not poly.is_valid:
            poly = shapely.make_valid(poly)
        if poly.is_empty or poly.area <= 0:
            continue
        coords = shapely.get_coordinates(shapely.constrained_delaunay_triangles(poly))
        out.extend(map(tuple, coords.reshape(-1, 4, 2)[:, :3].reshape(-1, 2).tolist()))
    return out


def _p3(x: float, y: float, z: float = 0.0) -> fg.Point3:
    return fg.Point3(x=float(x), y=float(y), z=float(z))


def _loop(points, c: fg.Color, thickness: float = 0.008, z: float = 0.0) -> fg.LinePrimitive:
    z, point = float(z), fg.Point3
    return fg.LinePrimitive(type=fg.LinePrimitiveLineType.LineLoop, pose=_pose(0, 0), thickness=thickness,
                            scale_invariant=False, points=[point(x=float(x), y=float(y), z=z) for x, y in points],
                            color=c)


class ReferenceSceneBuilder(SceneBuilder):
    def floor(self, stamp: int) -> fg.SceneUpdate:
        ts = timestamp(stamp)
        entities = []
        if self.region:
            texts = []
            if self.estop:
                cx = sum(x for x, _ in self.region) / len(self.region)
                cy = max(y for _, y in self.region)
                texts.append(fg.TextPrimitive(pose=_pose(cx, cy + 0.1, 0.05), billboard=True, font_size=18,
                                              scale_invariant=True, color=_rgba(0.9, 0, 0), text="E-STOP"))
            entities.append(fg.SceneEntity(timestamp=ts, frame_id=FLOOR, id="region",
                                           lines=[_loop(self.region, _rgba(0, 0, 0), 0.015)], texts=texts))
        cells = {c.robot: c for c in self.snapshot.robots} if self.snapshot else {}
        for rid, r in self.robots.items():
            entities.append(self._robot_entity(rid, r, cells.get(rid), ts))
            entities.append(self._body_entity(rid, r, ts))
        return fg.SceneUpdate(entities=entities)

    def _robot_entity(self, rid: str, r: _Robot, cell, ts: fg.Timestamp) -> fg.SceneEntity:
        c_line, c_fill = colour(r.index), colour(r.index, 0.35)
        lines, tris, spheres, texts = [], [], [], []
        if cell is not None:
            cx, cy, g = cell.x, cell.y, cell.guaranteed_radius
            if cell.cell:
                points = triangles(cell.cell)
                if points:
                    tris.append(fg.TriangleListPrimitive(pose=_pose(0, 0, -0.002),
                                                         points=[fg.Point3(x=x, y=y, z=0.0) for x, y in points],
                                                         color=_rgba(0.6, 0.6, 0.6, 0.3) if cell.held else c_fill))
                for piece in cell.cell:
                    lines.append(_loop(piece.exterior, _rgba(0, 0, 0), 0.006))
        elif r.pose is not None:
            cx, cy = r.pose.x, r.pose.y
            g = max(0.0, r.sensing_radius - (r.uncertainty if self.scheme == "awgv" else 0.0))
        else:
            return fg.SceneEntity(timestamp=ts, frame_id=FLOOR, id=f"robot/{rid}")
        if r.sensing_radius > 0:
            lines.append(_loop(circle(cx, cy, r.sensing_radius), c_line, 0.004, 0.001))
        if g > 0:
            lines.append(_loop(circle(cx, cy, g), c_line, 0.012, 0.002))
        if r.uncertainty > 0:
            lines.append(_loop(circle(cx, cy, r.uncertainty, 24), _rgba(0, 0, 0), 0.003, 0.003))
        if r.target is not None:
            t = r.target
            spheres.append(fg.SpherePrimitive(pose=_pose(t.x, t.y, 0.01), size=fg.Vector3(x=0.04, y=0.04, z=0.01),
                                              color=c_line))
            lines.append(fg.LinePrimitive(type=fg.LinePrimitiveLineType.LineStrip, pose=_pose(0, 0), thickness=0.004,
                                          points=[_p3(cx, cy, 0.004), _p3(t.x, t.y, 0.004)], color=c_line))
        if len(r.trail) >= 2:
            n = len(r.trail)
            base = PALETTE[r.index % len(PALETTE)]
            lines.append(fg.LinePrimitive(type=fg.LinePrimitiveLineType.LineStrip, pose=_pose(0, 0), thickness=0.008,
                                          points=[_p3(x, y, 0.003) for _, x, y in r.trail],
                                          colors=[fg.Color(r=base[0], g=base[1], b=base[2], a=0.1 + 0.9 * k / (n - 1))
                                                  for k in range(n)]))
        label = rid
        if cell is not None and cell.held:
            label += f" (held: {cell.held_because})" if cell.held_because else " (held)"
        if r.reason in STOP_REASONS:
            label += f" stopped: {r.reason}"
        texts.append(fg.TextPrimitive(pose=_pose(cx, cy + 0.2, 0.2), billboard=True, font_size=14,
                                      scale_invariant=True,
                                      color=_rgba(0.85, 0, 0) if label != rid else _rgba(0, 0, 0), text=label))
        return fg.SceneEntity(timestamp=ts, frame_id=FLOOR, id=f"robot/{rid}", lines=lines, triangles=tris,
                              spheres=spheres, texts=texts,
                              metadata=[fg.KeyValuePair(key="reason", value=r.reason),
                                        fg.KeyValuePair(key="x", value=f"{cx:.4f}"),
                                        fg.KeyValuePair(key="y", value=f"{cy:.4f}"),
                                        fg.KeyValuePair(key="held", value=str(bool(cell is not None and cell.held))),
                                        fg.KeyValuePair(key="held_because",
                                                        value=(cell.held_because or "") if cell is not None else "")])

    def _body_entity(self, rid: str, r: _Robot, ts: fg.Timestamp) -> fg.SceneEntity:
        if r.pose is None:
            return fg.SceneEntity(timestamp=ts, frame_id=robot_frame(rid), id=f"body/{rid}", frame_locked=True)
        stopped = r.reason in STOP_REASONS
        body = _rgba(0.85, 0.1, 0.1, 0.9) if stopped else colour(r.index, 0.9)
        lines = [] if r.pattern_outline is None else [_loop(r.pattern_outline, colour(r.index), 0.006, 0.004)]
        return fg.SceneEntity(
            timestamp=ts, frame_id=robot_frame(rid), id=f"body/{rid}", frame_locked=True, lines=lines,
            cylinders=[fg.CylinderPrimitive(pose=_pose(0, 0, 0.05),
                                            size=fg.Vector3(x=2 * ROBOT_RADIUS, y=2 * ROBOT_RADIUS, z=0.1),
                                            bottom_scale=1.0, top_scale=1.0, color=body)],
            arrows=[fg.ArrowPrimitive(pose=_pose(0, 0, 0.11), shaft_length=ROBOT_RADIUS, shaft_diameter=0.02,
                                      head_length=0.06, head_diameter=0.05, color=_rgba(0, 0, 0))])


