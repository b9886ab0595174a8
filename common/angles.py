"""Plane angles: the one (−π, π] wrap and the one 2-D rotation of the project.

Tiny on purpose (math and numpy only): the driver and the tracker import it without loading
shapely or the coverage core."""
from __future__ import annotations

import math

import numpy as np


def wrap_angle(theta: float) -> float:
    """An angle wrapped to (−π, π] (rad): the one wrap of headings used by the core, the
    tracker and the robot driver."""
    w = math.remainder(theta, 2 * math.pi)   # in [−π, π]
    return math.pi if w == -math.pi else w


def rotation(theta: float) -> np.ndarray:
    """R(θ) = [[cos θ, −sin θ], [sin θ, cos θ]] (θ in radians, counter-clockwise)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])
