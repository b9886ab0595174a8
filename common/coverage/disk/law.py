"""Control laws of the disk schemes (7), (15) and their coverage state.  Floor frame; positions
in metres, u in m/s (per unit gain α_i).

Both laws are boundary integrals over the exact cell boundaries found by common.coverage.disk.envelope's
polar envelope: in closed form for a constant φ (envelope.branch_flux for the branches), else
with Gauss–Legendre nodes on every arc / branch piece, φ evaluated there:

- (7) power:  u_i = α_i ∫_{∂P_i^R ∩ ∂S_i} n_i φ ds.
- (15) AWGV:  u_i = α_i [ ∫_{∂G_i^R ∩ ∂S_i^g} n_i φ ds
                       + Σ_j ∫_{∂G_i^R ∩ ∂H_ij} φ e_i / ‖e_j − e_i‖ ds
                       − Σ_j ∫_{∂G_j^R ∩ ∂H_ji} φ e_i / ‖e_i − e_j‖ ds ],
  e_k = (q − q_k)/‖q − q_k‖.  Derivation: on ∂H_ij, f = ‖q−q_j‖ − ‖q−q_i‖ − 2a_ij = 0 with
  ∇_q f = e_j − e_i and ∂f/∂q_i = e_i, so a motion δ of q_i moves the branch along G_i's
  outward normal −∇f/‖∇f‖ by e_i·δ/‖e_j − e_i‖; on G_j's branch ∂H_ji (g = ‖q−q_i‖ −
  ‖q−q_j‖ − 2a_ji, ∂g/∂q_i = −e_i) it moves G_j's boundary by −e_i·δ/‖e_i − e_j‖.
  Both equal α_i ∂H/∂q_i (checked against finite differences in tests/test_laws.py).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Callable

import numpy as np
from shapely.geometry.base import BaseGeometry

from common.coverage.density import UNIFORM, Density
from common.coverage.disk import envelope as geo
from common.coverage.disk.cells import DiskCells, disk_cells
from common.coverage.metrics import coverage_ratio, disk_area_efficiency
from common.coverage.neighbours import neighbours_of
from common.coverage.region import Region
from common.coverage.types import Agent, CoverageState, DiskScheme


class LazyCells(Sequence):
    """A read-only list of cells computed on first use.  The laws and H never use the polygons
    (they integrate on the exact curves), so a step that only needs u and H (a simulation, a
    sweep) does not pay for them; the planner, which publishes the cells, computes them once.

    rings(): the same cells as vertex arrays, for a publisher that needs coordinates, not
    shapely geometry (the planner's snapshot): star-shaped cells (the usual case) come straight
    from the envelope's vertices, the others from the polygons."""

    def __init__(self, compute: Callable[[], list[BaseGeometry]],
                 star_rings: Callable[[], list] | None = None,
                 some: Callable[[list[int]], list[BaseGeometry]] | None = None) -> None:
        self._compute: Callable[[], list[BaseGeometry]] | None = compute
        self._cells: list[BaseGeometry] | None = None
        self._star_rings = star_rings  # per cell (exterior, area), [] (empty) or None (not one star ring)
        self._some = some              # the polygons of some cells only (the rest empty)
        self._rings: list[list[Ring]] | None = None

    def _get(self) -> list[BaseGeometry]:
        if self._cells is None:
            assert self._compute is not None
            self._cells, self._compute = self._compute(), None
        return self._cells

    def rings(self) -> list[list[Ring]]:
        """Per cell, its polygons as (exterior (k, 2), holes [(h, 2)], area m²): rings counter-
        clockwise as the polygons' (same coordinates), not closed, floor frame (m); [] if empty."""
        if self._rings is None:
            fast = self._star_rings() if self._star_rings is not None and self._cells is None else None
            if fast is None:
                self._rings = [geometry_rings(c) for c in self._get()]
            else:
                # (`None in fast`: a C-level scan; the list of the others only when there are some)
                rest = [k for k, ring in enumerate(fast) if ring is None] if None in fast else None
                polys = (self._some(rest) if self._some is not None else self._get()) if rest else None
                self._rings = [[(ring[0], [], ring[1])] if ring else (geometry_rings(polys[k]) if ring is None else [])
                               for k, ring in enumerate(fast)]
        return self._rings

    def __getitem__(self, k):
        return self._get()[k]

    def __len__(self) -> int:
        return len(self._get())

    def __eq__(self, other) -> bool:
        return list(self._get()) == list(other) if isinstance(other, Sequence) else NotImplemented

    __hash__ = None  # type: ignore[assignment]  (mutable-looking sequence, like list)

    def __repr__(self) -> str:
        return f"LazyCells({'not computed' if self._cells is None else self._cells!r})"


Ring = tuple  # (exterior (k, 2) ndarray, holes: list of (h, 2) ndarrays, area m²)


def geometry_rings(geom: BaseGeometry) -> list[Ring]:
    """A (Multi)Polygon cell's polygon parts as (exterior, holes, area), rings not closed (m)."""
    if geom is None or geom.is_empty:
        return []
    parts = [geom] if geom.geom_type == "Polygon" else [g for g in getattr(geom, "geoms", []) if g.geom_type == "Polygon"]
    return [(np.asarray(p.exterior.coords)[:-1], [np.asarray(h.coords)[:-1] for h in p.interiors], float(p.area))
            for p in parts]


def _phi(density: Density, pts: np.ndarray) -> np.ndarray | float:
    """φ at points of any leading shape (..., 2); a constant φ as one float (broadcasts)."""
    if getattr(density, "is_uniform", False):
        return float(density(pts.reshape(-1, 2)[:1])[0]) if pts.size else 0.0
    flat = pts.reshape(-1, 2)
    return np.asarray(density(flat), float).reshape(pts.shape[:-1])


def disk_law(cells: DiskCells, density: Density = UNIFORM, nodes: int = 5) -> np.ndarray:
    """∂H/∂q_i (n, 2) for the power (7) or AWGV (15) scheme, without gains (φ·m)."""
    p = cells.pieces
    n = cells.n
    if len(p.owner) == 0:
        return np.zeros((n, 2))
    q0 = cells.positions
    if getattr(density, "is_uniform", False):
        # constant φ: closed forms (arcs: R (sin ψ1 − sin ψ0, cos ψ0 − cos ψ1); branches:
        # envelope.branch_flux), with the masses' areas in the same pass
        r = cells.uncertainty if cells.scheme == "awgv" else None
        value, flux = geo.uniform_value(density), geo.uniform_integrals(p, q0, n, r)[1]
        return flux.copy() if value == 1.0 else value * flux   # (the integrals are cached: a copy)
    grad = np.zeros((n, 2))
    kind = p.constraints.kind[p.hi]
    # Arc term: the sensing circle translates with q_i, so its normal speed is n·δ.
    idx, q, nds, _ = geo.boundary_nodes(p, q0, kind == geo.DISK, nodes)
    if len(idx):
        np.add.at(grad, p.owner[idx], (np.asarray(_phi(density, q))[..., None] * nds).sum(axis=1))
    if cells.scheme == "awgv":
        # When r_i + r_j = 0 the branches ∂H_ij and ∂H_ji coincide (no neutral strip) and the
        # two terms of the pair cancel exactly; skip them (they grow like 1/‖q_i − q_j‖).
        r = cells.uncertainty
        hyp = kind == geo.HYPERBOLA
        partner = np.where(hyp, p.constraints.other[p.hi], 0)
        hyp &= r[p.owner] + r[partner] >= geo._PAIR_TIE
        idx, q, _, ds = geo.boundary_nodes(p, q0, hyp, nodes)
        if len(idx):
            owner = p.owner[idx]
            other = p.constraints.other[p.hi[idx]]
            d_own = q - q0[owner][:, None, :]
            d_oth = q - q0[other][:, None, :]
            e_i = d_own / np.linalg.norm(d_own, axis=-1, keepdims=True)
            e_j = d_oth / np.linalg.norm(d_oth, axis=-1, keepdims=True)
            gap = np.linalg.norm(e_j - e_i, axis=-1)
            f = _phi(density, q) * ds / np.maximum(gap, 1e-300)
            np.add.at(grad, owner, (f[..., None] * e_i).sum(axis=1))     # G_i's own branch
            np.add.at(grad, other, -(f[..., None] * e_j).sum(axis=1))    # moves with q_j too
    return grad


def angular_samples(density: Density, agents: Sequence[Agent], base: int = 8) -> int:
    """Even angles per turn for the piece bins: `base` for uniform φ; for non-uniform φ
    enough that an arc piece is no longer than φ's length scale (σ of its narrowest bump,
    grid spacing; R/2 when unknown), at least 2·base and at most 256, so each Gauss panel
    sees a smooth, resolved φ."""
    if getattr(density, "is_uniform", False) or not len(agents):
        return base
    R = max(a.sensing_radius for a in agents)
    scale = getattr(density, "length_scale", None) or 0.5 * R
    return int(min(256, max(2 * base, math.ceil(2 * math.pi * R / scale))))


def _gains(agents: Sequence[Agent]) -> list[float]:
    """α_i of the agents as floats (a list: at small n cheaper than an array); a non-finite
    gain raises ValueError naming the agent."""
    gains = [float(a.gain) for a in agents]
    if math.isfinite(sum(gains)):  # (a NaN or inf anywhere makes the sum non-finite)
        return gains
    for a, g in zip(agents, gains):
        if not math.isfinite(g):
            raise ValueError(f"agent {a.id!r}: gain must be finite, got {a.gain!r}")
    return gains


def disk_state(scheme: DiskScheme, region: Region, agents: Sequence[Agent], density: Density = UNIFORM,
               *, full_cells: bool = True, samples: int | None = None) -> CoverageState:
    """Cells, raw laws, objective and metrics of one iteration of a disk scheme.

    Cells are the r-limited P_i^R / G_i^R (polygons; arcs inscribed), but cell_mass, H and u
    come from exact quadrature on the true arcs and branches.  full_cells: the full P_i / G_i,
    computed lazily on first access (the laws do not need them); False gives None."""
    n = len(agents)
    samples = samples or angular_samples(density, agents)
    limited = disk_cells(scheme, region, agents, limited=True, samples=samples)
    pieces = limited.pieces
    if len(pieces.owner) and getattr(density, "is_uniform", False):
        # constant φ: the laws (disk_law) and the masses (DiskCells.masses) from one call of the
        # closed forms, which give both (the same arrays those two return, without their checks)
        value = geo.uniform_value(density)
        area, flux = geo.uniform_integrals(pieces, limited.positions, n,
                                           limited.uncertainty if scheme == "awgv" else None)
        # (the integrals are cached on the pieces: copies)
        grad, mass = (flux.copy(), area.copy()) if value == 1.0 else (value * flux, value * area)
    else:
        grad = disk_law(limited, density)
        mass = limited.masses(density)  # (constant φ: the areas from the laws' pass)
    if n < 8:   # (np.add.reduce adds fewer than 8 values in order: the same sum in Python floats)
        H = 0.0
        for m in mass.tolist():
            H += m
    else:
        H = float(np.add.reduce(mass))  # (mass.sum() is this, through a Python-level wrapper)
    # unit gains (the usual team): u is the law itself (x · 1.0 = x), no multiply; disk_law's
    # array is its own (never cached).  (Gains equal to 1.0 are finite: _gains' checks only for
    # the others)
    u = grad if [a.gain for a in agents].count(1.0) == n else grad * np.array(_gains(agents))[:, None]
    full = LazyCells(lambda: disk_cells(scheme, region, agents, limited=False, samples=samples).polygons()) \
        if full_cells else None
    return CoverageState(
        scheme=scheme,
        cells=LazyCells(limited.polygons, limited.star_rings, lambda owners: limited.polygons(owners=owners)),  # type: ignore[arg-type]
        full_cells=full,
        common_region=None,
        cell_mass=mass,
        u=u if n else np.zeros((0, 2)),
        omega=np.zeros(n),
        H=H,
        Hr=coverage_ratio(H, region, density),
        Ha=disk_area_efficiency(H, limited.radii.tolist()),   # (the cells' radii: R_i − r_i, or R_i)
        neighbours=limited.neighbour_lists if limited.neighbour_lists is not None else neighbours_of(n, limited.pairs),
    )




def objective(scheme: DiskScheme, region: Region, agents: Sequence[Agent], density: Density = UNIFORM) -> float:
    """H of the disk schemes (6)/(14): Σ_i ∫ φ over the r-limited cells (φ units · m²)."""
    cells = disk_cells(scheme, region, agents, limited=True, samples=angular_samples(density, agents))  # type: ignore[arg-type]
    return float(cells.masses(density).sum())
