"""Cells on the wire, both directions: a shapely cell as PolygonRings (planner, simulation
writer) and PolygonRings back to a shapely cell (figures, checks). Floor frame, metres."""
from __future__ import annotations

from typing import Sequence

from shapely.geometry import MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry

from common.wire.messages import PolygonRings

MAX_RING_POINTS = 4096   # a longer exterior is simplified by 0.1 mm before it is sent


def polygon_rings(geom: BaseGeometry) -> list[PolygonRings]:
    """A cell as wire polygons (each piece: exterior and holes), tiny slivers dropped."""
    if geom is None or geom.is_empty:
        return []
    pieces = [geom] if isinstance(geom, Polygon) else [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon)]
    out = []
    for p in pieces:
        if p.area <= 1e-12 or len(p.exterior.coords) < 4:
            continue
        if len(p.exterior.coords) > MAX_RING_POINTS:
            p = p.simplify(1e-4)
        ext = [(float(x), float(y)) for x, y in p.exterior.coords[:-1]]
        holes = [[(float(x), float(y)) for x, y in h.coords[:-1]] for h in p.interiors if len(h.coords) >= 4]
        out.append(PolygonRings(exterior=ext, holes=holes[:64]))
    return out[:64]


def rings_polygon(rings: Sequence[PolygonRings]) -> BaseGeometry:
    """A recorded cell (its pieces' PolygonRings) as one shapely geometry (empty Polygon if none)."""
    polys = [Polygon(p.exterior, p.holes) for p in rings]
    return MultiPolygon(polys) if len(polys) > 1 else (polys[0] if polys else Polygon())
