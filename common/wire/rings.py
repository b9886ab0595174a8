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


def cells_rings(cells: Sequence[BaseGeometry]) -> list[list[PolygonRings]]:
    """Every cell as wire polygons, as polygon_rings gives them.  Cells that carry their own
    vertex arrays (the disk schemes' lazy cells: `rings()` → per cell [(exterior, holes,
    area)]) are sent from those, so no shapely geometry is built for a star-shaped cell;
    any other sequence goes through polygon_rings."""
    arrays = getattr(cells, "rings", None)
    if arrays is None:
        return [polygon_rings(c) for c in cells]
    out = []
    for parts in arrays():
        wire = []
        for ext, holes, area in parts:
            if area <= 1e-12 or len(ext) < 3:
                continue
            if len(ext) + 1 > MAX_RING_POINTS:  # as polygon_rings: simplified by 0.1 mm
                wire.extend(polygon_rings(Polygon(ext, holes)))
                continue
            wire.append(PolygonRings(exterior=[tuple(v) for v in ext.tolist()],
                                     holes=[[tuple(v) for v in h.tolist()] for h in holes if len(h) >= 3][:64]))
        out.append(wire[:64])
    return out


def rings_polygon(rings: Sequence[PolygonRings]) -> BaseGeometry:
    """A recorded cell (its pieces' PolygonRings) as one shapely geometry (empty Polygon if none)."""
    polys = [Polygon(p.exterior, p.holes) for p in rings]
    return MultiPolygon(polys) if len(polys) > 1 else (polys[0] if polys else Polygon())
