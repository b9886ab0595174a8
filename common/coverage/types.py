"""The coverage core's shared vocabulary: agents, the schemes, and what one iteration computes.

Every scheme module imports this one (and nothing imports a scheme module for these names), so
the schemes do not import each other. Light on purpose: no shapely or numpy at import time.
Floor frame; metres, radians, seconds."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, Sequence, get_args

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np
    from shapely.geometry.base import BaseGeometry

    from common.coverage.patterns import SensingPattern

Scheme = Literal["power", "awgv", "anisotropic"]
"""The chapter's three coverage schemes: power diagram (§2.2), AWGV cells (§2.3), anisotropic (§2.4)."""
SCHEMES: tuple[str, ...] = get_args(Scheme)
DiskScheme = Literal["power", "awgv"]
"""The schemes whose cells the disk engine (common.coverage.disk) computes."""
DISK_SCHEMES: tuple[str, ...] = get_args(DiskScheme)


@dataclass(frozen=True)
class Agent:
    """One agent: pose in the floor frame (m, rad), sensing and uncertainty (m), gains."""

    id: str
    position: tuple[float, float]     # q_i, floor frame, m
    heading: float = 0.0              # θ_i, rad (anisotropic scheme)
    sensing_radius: float = 0.3       # R_i, m (disk schemes)
    uncertainty: float = 0.0          # r_i, m (AWGV); guaranteed_radius = R_i - r_i
    pattern: SensingPattern | None = None  # SensingPattern (anisotropic scheme); None -> disk(sensing_radius)
    gain: float = 1.0                 # α_i (α_{i,u})
    rotation_gain: float = 1.0        # α_{i,ω}

    @property
    def guaranteed_radius(self) -> float:
        """R_i^g = R_i − r_i (m): radius of the disk sensed wherever in U_i the agent really is."""
        return self.sensing_radius - self.uncertainty


@dataclass
class CoverageState:
    """Everything one coverage iteration computes (see coverage_step)."""

    scheme: Scheme
    cells: list[BaseGeometry]               # per agent: P_i^R (power), G_i^R (awgv), W_i (anisotropic)
    full_cells: Sequence[BaseGeometry] | None  # P_i or G_i before the r-limit (computed on first use); None for anisotropic
    common_region: BaseGeometry | None      # W_c for anisotropic, else None
    cell_mass: np.ndarray                   # (n,) ∫_{cells[i]} φ
    u: np.ndarray                           # (n,2) raw law with gains, m/s, no saturation/constraint
    omega: np.ndarray                       # (n,) rad/s; zeros for disk schemes
    H: float
    Hr: float
    Ha: float
    neighbours: list[list[int]]
