"""One coverage iteration of any scheme (the dispatch), and the region constraint (17).
Floor frame; positions in metres, u in m/s (per unit gain α_i).

coverage_step hands the disk schemes to common.coverage.disk (cells and laws (7), (15) by the
polar envelope engine) and the anisotropic one to common.coverage.anisotropic (laws (26)-(27));
both return the CoverageState of common.coverage.types.
"""
from __future__ import annotations

import math
import struct
from collections.abc import Sequence

import numpy as np

from common.coverage.anisotropic import anisotropic_state
from common.coverage.density import UNIFORM, Density
from common.coverage.disk import disk_state
from common.coverage.region import Region
from common.coverage.types import DISK_SCHEMES, SCHEMES, Agent, CoverageState, Scheme  # noqa: F401  (re-exported)


def coverage_step(scheme: Scheme, region: Region, agents: Sequence[Agent], density: Density = UNIFORM,
                  *, full_cells: bool = True, samples: int | None = None) -> CoverageState:
    """Cells, raw laws, objective and metrics of one iteration of `scheme`.

    Disk schemes: cells are the r-limited P_i^R / G_i^R (polygons; arcs inscribed), but
    cell_mass, H and u come from exact quadrature on the true arcs and branches.
    full_cells: the full P_i / G_i, computed lazily on first access (the laws do not need
    them); False gives None.  The disk schemes are common.coverage.disk.disk_state,
    scheme="anisotropic" is common.coverage.anisotropic.anisotropic_state."""
    if scheme == "anisotropic":
        return anisotropic_state(region, agents, density)
    if scheme not in DISK_SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    return disk_state(scheme, region, agents, density, full_cells=full_cells, samples=samples)


# ---------------------------------------------------------------------------------------
# Region constraint (17)
# ---------------------------------------------------------------------------------------
# m: a step whose end lies less than this beyond an edge line of Ω_i^s does not cross it. An
# outward component below the position's rounding (a 1e-45 m/s drift of an agent on an edge)
# would otherwise make τ = 0 and drop the whole step, its motion along the edge included,
# though its end point rounds to a point inside
CROSSING_TOLERANCE = 1e-13
_FEW_ROOMS = 48  # agents × edges up to which constrain_step runs in Python floats (n ≤ 5 in a 9-gon: measured faster)


def _constrain_few(normals: np.ndarray, offsets: np.ndarray, agents: Sequence[Agent], u, dt: float) -> np.ndarray | None:
    """constrain_step for a few agents inside their Ω_i^s: the (n, m) tables' two edge products
    (q @ n and step @ n, numpy, so the same rounding) and then one (agent, edge) at a time in
    Python floats, bit-identical to _constrain_tables (at n = 3 in a 9-gon ~16 µs against ~27 µs
    for its ~20 numpy calls).  The same errors for a bad u; None where the tables are needed:
    no agents, an agent that is not a plain (x, y, r) row, or one outside its Ω_i^s (the
    projection)."""
    n = len(agents)
    try:  # the tables' own (x, y, r) table layout, so q @ n is computed on the same (n, 3) strides
        flat: list = []
        for a in agents:
            x, y = a.position
            flat += (x, y, a.uncertainty)
        # (struct packs a flat list ~4x cheaper than np.array converts a list of tuples)
        table = np.frombuffer(bytearray(struct.pack(f"{3 * n}d", *flat)), float).reshape(n, 3)
    except (TypeError, ValueError, struct.error):
        return None
    if n == 0:
        return None
    q = table[:, :2]
    step = dt * np.asarray(u, float).reshape(-1, 2)
    if step.shape != q.shape:
        raise ValueError(f"u: expected shape {q.shape}, got {np.asarray(u).shape}")
    out = []
    across = normals.T                      # (one view for both products)
    along = (q @ across).tolist()           # (n, m) n_m·q_i
    rates = (step @ across).tolist()        # (n, m) outward speed per edge
    edges = offsets.tolist()                # (once, not per agent)
    tolerance = CROSSING_TOLERANCE          # (a local: read per edge)
    for (x, y, r), (sx, sy), dots, speeds in zip(table.tolist(), step.tolist(), along, rates):
        if not (math.isfinite(sx) and math.isfinite(sy)):
            raise ValueError("u: contains non-finite values")
        if r < 0.0:                                  # max(r, 0.0), without the call
            r = 0.0
        tau = 1.0
        for c, dot, rate in zip(edges, dots, speeds):
            room = (c - r) - dot                     # distance to the shrunk edge line (m)
            if room < -1e-12:
                return None                          # outside Ω_i^s: projected by the tables
            if room < 0.0:
                room = 0.0
            if rate > room + tolerance and room / rate < tau:   # crosses the line within the step
                tau = room / rate
        out += (x + tau * sx, y + tau * sy)
    # (a few Python floats: np.array converts them cheaper than struct packs them, ~4k against
    # ~8k instructions at n = 3; above ~20 values struct is the cheaper)
    return np.array(out).reshape(n, 2)


def constrain_step(region: Region, agents: Sequence[Agent], u: np.ndarray, dt: float) -> np.ndarray:
    """(17): new positions (n, 2) = q_i + dt·u_i kept inside Ω_i^s = Ω ⊖ disk(r_i) (metres).

    An agent inside Ω_i^s moves along its step and stops where it would cross ∂Ω_i^s; an
    agent already outside is first projected onto Ω_i^s (nearest point).  If Ω_i^s is
    empty (r_i larger than Ω's inradius) the agent stays where it is."""
    normals, offsets = region.halfplanes
    if len(agents) * len(offsets) <= _FEW_ROOMS:
        few = _constrain_few(normals, offsets, agents, u, dt)
        if few is not None:
            return few
    return _constrain_tables(region, agents, u, dt)


def _constrain_tables(region: Region, agents: Sequence[Agent], u: np.ndarray, dt: float) -> np.ndarray:
    """constrain_step from (n, m) tables of every agent and edge (any team; the projection)."""
    try:  # one (x, y, r) table for the usual team; anything odd is read field by field below
        table = np.array([(*a.position, a.uncertainty) for a in agents], float)
    except (TypeError, ValueError):
        table = None
    if table is not None and table.shape == (len(agents), 3):
        q, r = table[:, :2], np.maximum(table[:, 2], 0.0)
    else:
        q = np.array([a.position for a in agents], float).reshape(-1, 2)
        r = np.maximum(np.array([a.uncertainty for a in agents], float).reshape(-1), 0.0)
    step = dt * np.asarray(u, float).reshape(-1, 2)
    if step.shape != q.shape:
        raise ValueError(f"u: expected shape {q.shape}, got {np.asarray(u).shape}")
    if not np.isfinite(step).all():
        raise ValueError("u: contains non-finite values")
    normals, offsets = region.halfplanes
    limit = offsets - r[:, None]                     # Ω_i^s = {n_m·x ≤ c_m − r_i} (convex Ω)
    room = limit - q @ normals.T                     # (n, m) distance to each shrunk edge line
    start, stuck = q, None
    if np.minimum.reduce(room, axis=None, initial=0.0) < -1e-12:  # rare: project onto Ω_i^s first
        outside = np.flatnonzero((room < -1e-12).any(axis=1))
        start = q.copy()
        stuck = np.zeros(len(q), bool)
        for k in outside.tolist():
            p = region.nearest_point(q[k], float(r[k]))
            if p is None:
                stuck[k] = True
            else:
                start[k] = p
        room = limit - start @ normals.T
    rate = step @ normals.T                          # (n, m) outward speed per edge
    # the fraction of the step to each edge it would cross within the step (room < 0 is
    # rounding: 0); only those (rate > room + CROSSING_TOLERANCE, so room / rate < 1: no
    # overflow) can shorten it
    room = np.maximum(room, 0.0)
    # (the other edges' entries are NaN, which fmin skips: no errstate, no masked divide)
    frac = room / np.where(rate > room + CROSSING_TOLERANCE, rate, np.nan)
    tau = np.fmin.reduce(frac, axis=1, initial=1.0)
    out = start + tau[:, None] * step
    if stuck is not None:
        out[stuck] = q[stuck]
    return out
