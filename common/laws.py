"""Control laws of the disk schemes (7), (15), the dispatch for all three schemes, and the
region constraint (17).  Floor frame; positions in metres, u in m/s (per unit gain α_i).

Both laws are boundary integrals over the exact cell boundaries found by common.geometry's
polar envelope (Gauss–Legendre nodes on every arc / branch piece, φ evaluated there):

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

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
from shapely.geometry.base import BaseGeometry

from common import geometry as geo
from common.cells import Agent, DiskCells, disk_cells, neighbours_of
from common.density import UNIFORM, Density
from common.metrics import area_efficiency, coverage_ratio
from common.region import Region

Scheme = Literal["power", "awgv", "anisotropic"]
SCHEMES: tuple[str, ...] = ("power", "awgv", "anisotropic")


@dataclass
class CoverageState:
    """Everything one coverage iteration computes (see coverage_step)."""

    scheme: Scheme
    cells: list[BaseGeometry]               # per agent: P_i^R (power), G_i^R (awgv), W_i (anisotropic)
    full_cells: list[BaseGeometry] | None   # P_i or G_i before the r-limit; None for anisotropic
    common_region: BaseGeometry | None      # W_c for anisotropic, else None
    cell_mass: np.ndarray                   # (n,) ∫_{cells[i]} φ
    u: np.ndarray                           # (n,2) raw law with gains, m/s, no saturation/constraint
    omega: np.ndarray                       # (n,) rad/s; zeros for disk schemes
    H: float
    Hr: float
    Ha: float
    neighbours: list[list[int]]


def _phi(density: Density, pts: np.ndarray) -> np.ndarray:
    """φ at points of any leading shape (..., 2)."""
    flat = pts.reshape(-1, 2)
    return np.asarray(density(flat), float).reshape(pts.shape[:-1])


def disk_law(cells: DiskCells, density: Density = UNIFORM, nodes: int = 6) -> np.ndarray:
    """∂H/∂q_i (n, 2) for the power (7) or AWGV (15) scheme, without gains (φ·m)."""
    p = cells.pieces
    n = cells.n
    grad = np.zeros((n, 2))
    if len(p.owner) == 0:
        return grad
    kind = p.constraints.kind[p.hi]
    q0 = cells.positions
    # Arc term: on the circle t = R, n ds = R u dψ.
    idx, q, u, t, _, wpsi = geo.boundary_nodes(p, q0, kind == geo.DISK, nodes)
    if len(idx):
        f = _phi(density, q) * t * wpsi
        contrib = (f[..., None] * u).sum(axis=1)
        np.add.at(grad, p.owner[idx], contrib)
    if cells.scheme == "awgv":
        idx, q, u, t, dt, wpsi = geo.boundary_nodes(p, q0, kind == geo.HYPERBOLA, nodes)
        if len(idx):
            other = p.constraints.other[p.hi[idx]]
            ds = np.sqrt(t * t + dt * dt) * wpsi
            d_other = q - q0[other][:, None, :]
            e_j = d_other / np.linalg.norm(d_other, axis=-1, keepdims=True)
            e_i = u
            gap = np.linalg.norm(e_j - e_i, axis=-1)
            f = _phi(density, q) * ds / np.maximum(gap, 1e-300)
            np.add.at(grad, p.owner[idx], (f[..., None] * e_i).sum(axis=1))
            np.add.at(grad, other, -(f[..., None] * e_j).sum(axis=1))
    return grad


def _gains(agents: Sequence[Agent]) -> np.ndarray:
    return np.array([a.gain for a in agents], float).reshape(-1)


def coverage_step(scheme: Scheme, region: Region, agents: Sequence[Agent], density: Density = UNIFORM,
                  *, full_cells: bool = True, samples: int = 32) -> CoverageState:
    """Cells, raw laws, objective and metrics of one iteration of `scheme`.

    Disk schemes: cells are the r-limited P_i^R / G_i^R (polygons; arcs inscribed), but
    cell_mass, H and u come from exact quadrature on the true arcs and branches.
    full_cells=False skips the full P_i / G_i (not needed by the laws; the planner's hot
    path).  scheme="anisotropic" delegates to common.anisotropic.anisotropic_state."""
    if scheme == "anisotropic":
        from common.anisotropic import anisotropic_state  # imported late: separate module/owner

        return anisotropic_state(region, agents, density)
    if scheme not in ("power", "awgv"):
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    n = len(agents)
    limited = disk_cells(scheme, region, agents, limited=True, samples=samples)
    mass = limited.masses(density)
    grad = disk_law(limited, density)
    H = float(mass.sum())
    full = disk_cells(scheme, region, agents, limited=False, samples=samples).polygons() if full_cells and n else None
    return CoverageState(
        scheme=scheme,
        cells=limited.polygons(),
        full_cells=full if full_cells else None,
        common_region=None,
        cell_mass=mass,
        u=grad * _gains(agents)[:, None] if n else np.zeros((0, 2)),
        omega=np.zeros(n),
        H=H,
        Hr=coverage_ratio(H, region, density),
        Ha=area_efficiency(H, agents, scheme),
        neighbours=neighbours_of(n, limited.pairs),
    )


def objective(scheme: Scheme, region: Region, agents: Sequence[Agent], density: Density = UNIFORM) -> float:
    """H of the disk schemes (6)/(14): Σ_i ∫ φ over the r-limited cells (φ units · m²)."""
    cells = disk_cells(scheme, region, agents, limited=True)  # type: ignore[arg-type]
    return float(cells.masses(density).sum())


# ---------------------------------------------------------------------------------------
# Region constraint (17)
# ---------------------------------------------------------------------------------------
def constrain_step(region: Region, agents: Sequence[Agent], u: np.ndarray, dt: float) -> np.ndarray:
    """(17): new positions (n, 2) = q_i + dt·u_i kept inside Ω_i^s = Ω ⊖ disk(r_i) (metres).

    An agent inside Ω_i^s moves along its step and stops where it would cross ∂Ω_i^s; an
    agent already outside is first projected onto Ω_i^s (nearest point).  If Ω_i^s is
    empty (r_i larger than Ω's inradius) the agent stays where it is."""
    q = np.array([a.position for a in agents], float).reshape(-1, 2)
    step = dt * np.asarray(u, float).reshape(-1, 2)
    if step.shape != q.shape:
        raise ValueError(f"u: expected shape {q.shape}, got {np.asarray(u).shape}")
    if not np.isfinite(step).all():
        raise ValueError("u: contains non-finite values")
    normals, offsets = geo.region_halfplanes(region.vertices)
    out = q.copy()
    for k, agent in enumerate(agents):
        r = max(float(agent.uncertainty), 0.0)
        c = offsets - r  # Ω_i^s = {n_m·x ≤ c_m} (convex Ω: edges moved inwards by r)
        start = q[k]
        if (normals @ start - c > 1e-12).any():
            start = _project_convex(region, r, start)
            if start is None:
                continue
        rate = normals @ step[k]
        room = np.maximum(c - normals @ start, 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            limits = np.where(rate > 0, room / rate, np.inf)
        tau = min(1.0, float(limits.min()))
        out[k] = start + tau * step[k]
    return out


def _project_convex(region: Region, margin: float, point: np.ndarray) -> np.ndarray | None:
    """Nearest point of Ω ⊖ disk(margin) to `point` (None if that set is empty)."""
    import shapely

    poly = region.shrunk(margin)
    if poly.is_empty:
        return None
    p = shapely.Point(point)
    if poly.covers(p):
        return np.asarray(point, float)
    nearest = poly.exterior.interpolate(poly.exterior.project(p))
    return np.array([nearest.x, nearest.y])
