"""Density φ: Ω -> R+ (importance of each floor point), floor frame, metres.

Every scheme weights its cells, objective and laws by φ. Four kinds:

- `uniform()`: φ ≡ value (1 in every chapter study); mass is the exact area times value.
- `gaussian_mixture(bumps, base)`: φ(q) = base + Σ_k w_k exp(−‖q − μ_k‖² / (2σ_k²)).
- `from_callable(f)`: any vectorised function (k, 2) -> (k,) of non-negative values.
- `from_grid(xs, ys, values)`: bilinear interpolation of samples on a rectilinear grid.

`Density.mass(geom)` = ∫_geom φ dq. For non-uniform φ it triangulates the geometry
(constrained Delaunay, holes respected), pre-splits triangles to the density's length scale
(smallest σ, grid spacing) and then refines each triangle adaptively with a degree-5
7-point Gauss rule until the 1-level and 4-child estimates agree to rtol (default 1e-6).
Accuracy: relative error ~1e-9 of the mass for smooth φ at the default (Gaussians with σ
down to 1/200 of the geometry are tested against erf/analytic integrals at 1e-6); bilinear
grids are exact on linear data and tested at 1e-6. The integral is over the polygon given (cells of curved
patterns are already polygonised upstream).
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from common.errors import CovfleetError

# Degree-5 Gauss rule on a triangle (Strang & Fix / Dunavant 7 points): barycentric
# coordinates and weights summing to 1 (multiply by the triangle area).
_A1, _B1 = 0.059715871789770, 0.470142064105115
_A2, _B2 = 0.797426985353087, 0.101286507323456
_W0, _W1, _W2 = 0.225, 0.132394152788506, 0.125939180544827
_GAUSS_BARY = np.array(
    [
        [1 / 3, 1 / 3, 1 / 3],
        [_A1, _B1, _B1], [_B1, _A1, _B1], [_B1, _B1, _A1],
        [_A2, _B2, _B2], [_B2, _A2, _B2], [_B2, _B2, _A2],
    ]
)
_GAUSS_W = np.array([_W0, _W1, _W1, _W1, _W2, _W2, _W2])

_MAX_LEVELS = 12
_MAX_TRIANGLES = 400_000  # refinement budget per mass() call; beyond it the estimate is accepted


class DensityError(CovfleetError, ValueError):
    """A density was specified with invalid values; the message names the field and value."""


class Density:
    """φ: Ω -> R+ in the floor frame (metres). Call with (k, 2) points -> (k,) values >= 0."""

    is_uniform: bool = False
    # Smallest feature size of φ in metres (σ of the narrowest bump, grid spacing); the
    # quadrature pre-splits triangles to this size so a narrow bump cannot be missed.
    length_scale: float | None = None

    def __call__(self, xy: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def mass(self, geom: BaseGeometry | None, rtol: float = 1e-6) -> float:
        """∫_geom φ dq in (units of φ)·m². Empty or None geometry -> 0. Lines and points -> 0.

        `rtol` bounds the refinement estimate |4-child − 1-level| relative to the mass; the
        accepted 4-child value is far better than that (measured ~1e-9 relative at 1e-6)."""
        return float(self.mass_many([geom], rtol)[0])

    def mass_many(self, geoms: Sequence[BaseGeometry | None], rtol: float = 1e-6) -> np.ndarray:
        """Masses of several geometries, (n,) array: one triangulation and one refinement for
        all, each geometry with its own error budget (same accuracy as mass())."""
        tris, owner = _triangles_many(geoms)
        return _adaptive_integrals(self, tris, owner, len(geoms), rtol, self.length_scale)


class _Uniform(Density):
    is_uniform = True

    def __init__(self, value: float = 1.0) -> None:
        if not (math.isfinite(value) and value > 0):
            raise DensityError(f"uniform density: value must be a positive finite number, got {value!r}")
        self.value = float(value)

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        xy = _as_points(xy)
        return np.full(len(xy), self.value)

    def mass(self, geom: BaseGeometry | None, rtol: float = 1e-6) -> float:
        if geom is None or geom.is_empty:
            return 0.0
        return self.value * float(geom.area)

    def mass_many(self, geoms: Sequence[BaseGeometry | None], rtol: float = 1e-6) -> np.ndarray:
        arr = np.array([g if g is not None else shapely.Polygon() for g in geoms], dtype=object)
        if len(arr) == 0:
            return np.zeros(0)
        return self.value * shapely.area(arr)

    def __repr__(self) -> str:
        return f"uniform({self.value})" if self.value != 1.0 else "uniform()"


class _GaussianMixture(Density):
    def __init__(self, means: np.ndarray, sigmas: np.ndarray, weights: np.ndarray, base: float) -> None:
        self.means, self.sigmas, self.weights, self.base = means, sigmas, weights, base
        self.length_scale = float(sigmas.min())

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        xy = _as_points(xy)
        x, y = xy[:, 0], xy[:, 1]
        out = np.full(len(xy), self.base)
        for (mx, my), s, w in zip(self.means, self.sigmas, self.weights):  # few bumps: no (k, B) temporaries
            out += w * np.exp(((x - mx) ** 2 + (y - my) ** 2) * (-0.5 / (s * s)))
        return out

    def __repr__(self) -> str:
        bumps = [(tuple(m), s, w) for m, s, w in zip(self.means.tolist(), self.sigmas, self.weights)]
        return f"gaussian_mixture({bumps}, base={self.base})"


class _Callable(Density):
    def __init__(self, f: Callable[[np.ndarray], np.ndarray], length_scale: float | None) -> None:
        self.f = f
        self.length_scale = length_scale

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        xy = _as_points(xy)
        out = np.asarray(self.f(xy), dtype=float)
        if out.shape == ():
            out = np.full(len(xy), float(out))
        if out.shape != (len(xy),):
            raise DensityError(f"density callable: expected shape ({len(xy)},) for {len(xy)} points, got {out.shape}")
        if not np.isfinite(out).all() or (out < 0).any():
            k = int(np.argmax(~np.isfinite(out) | (out < 0)))
            raise DensityError(f"density callable: value at {xy[k].tolist()} is {out[k]!r}; φ must be finite and >= 0")
        return out


class _Grid(Density):
    def __init__(self, xs: np.ndarray, ys: np.ndarray, values: np.ndarray) -> None:
        self.xs, self.ys, self.values = xs, ys, values
        self.length_scale = float(min(np.diff(xs).min(), np.diff(ys).min()))

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        xy = _as_points(xy)
        xs, ys, v = self.xs, self.ys, self.values
        # Points outside the grid take the value at the nearest grid edge (clamped).
        x = np.clip(xy[:, 0], xs[0], xs[-1])
        y = np.clip(xy[:, 1], ys[0], ys[-1])
        i = np.clip(np.searchsorted(xs, x, side="right") - 1, 0, len(xs) - 2)
        j = np.clip(np.searchsorted(ys, y, side="right") - 1, 0, len(ys) - 2)
        tx = (x - xs[i]) / (xs[i + 1] - xs[i])
        ty = (y - ys[j]) / (ys[j + 1] - ys[j])
        return (
            v[j, i] * (1 - tx) * (1 - ty)
            + v[j, i + 1] * tx * (1 - ty)
            + v[j + 1, i] * (1 - tx) * ty
            + v[j + 1, i + 1] * tx * ty
        )


def uniform(value: float = 1.0) -> Density:
    """φ ≡ value (default 1, as in every chapter study)."""
    return _Uniform(value)


def gaussian_mixture(bumps: Sequence[tuple[Sequence[float], float, float]], base: float = 0.0) -> Density:
    """φ(q) = base + Σ_k w_k exp(−‖q − μ_k‖² / (2σ_k²)); bumps = [((μx, μy) m, σ m, w), ...]."""
    if not (isinstance(base, (int, float)) and math.isfinite(base) and base >= 0):
        raise DensityError(f"gaussian density: base must be a finite number >= 0, got {base!r}")
    if len(bumps) == 0:
        if base > 0:
            return _Uniform(float(base))
        raise DensityError("gaussian density: bumps is empty and base is 0, so φ would be 0 everywhere")
    means, sigmas, weights = [], [], []
    for k, bump in enumerate(bumps):
        try:
            mean, sigma, weight = bump
            mx, my = (float(c) for c in mean)
            sigma, weight = float(sigma), float(weight)
        except (TypeError, ValueError):
            raise DensityError(f"gaussian density: bumps[{k}] must be ((mx, my), sigma, weight), got {bump!r}") from None
        if not (math.isfinite(mx) and math.isfinite(my)):
            raise DensityError(f"gaussian density: bumps[{k}].mean must be finite, got {list(mean)!r}")
        if not (math.isfinite(sigma) and sigma > 0):
            raise DensityError(f"gaussian density: bumps[{k}].sigma must be > 0, got {sigma!r}")
        if not (math.isfinite(weight) and weight >= 0):
            raise DensityError(f"gaussian density: bumps[{k}].weight must be >= 0, got {weight!r}")
        means.append((mx, my))
        sigmas.append(sigma)
        weights.append(weight)
    return _GaussianMixture(np.array(means), np.array(sigmas), np.array(weights), float(base))


def from_callable(f: Callable[[np.ndarray], np.ndarray], length_scale: float | None = None) -> Density:
    """Wrap a vectorised φ: f((k, 2) floor points, m) -> (k,) values >= 0.

    `length_scale` (m), if given, is the smallest feature of f; quadrature pre-splits to it
    so that features narrower than the cell are not missed."""
    if not callable(f):
        raise DensityError(f"density callable: expected a function (k, 2) -> (k,), got {f!r}")
    if length_scale is not None and not (math.isfinite(length_scale) and length_scale > 0):
        raise DensityError(f"density callable: length_scale must be > 0, got {length_scale!r}")
    return _Callable(f, length_scale)


def from_grid(xs: np.ndarray, ys: np.ndarray, values: np.ndarray) -> Density:
    """Bilinear φ from samples values[j, i] = φ(xs[i], ys[j]) (the shape np.meshgrid(xs, ys) gives).

    xs and ys are strictly increasing (m); points outside the grid take the nearest edge value."""
    xs = np.asarray(xs, dtype=float)
    ys = np.asarray(ys, dtype=float)
    values = np.asarray(values, dtype=float)
    for name, a in (("xs", xs), ("ys", ys)):
        if a.ndim != 1 or len(a) < 2:
            raise DensityError(f"grid density: {name} must be a 1-D array of at least 2 coordinates, got shape {a.shape}")
        if not np.isfinite(a).all() or (np.diff(a) <= 0).any():
            raise DensityError(f"grid density: {name} must be finite and strictly increasing, got {a.tolist()}")
    if values.shape != (len(ys), len(xs)):
        raise DensityError(
            f"grid density: values must have shape (len(ys), len(xs)) = ({len(ys)}, {len(xs)}), got {values.shape}"
        )
    if not np.isfinite(values).all() or (values < 0).any():
        j, i = np.argwhere(~np.isfinite(values) | (values < 0))[0]
        raise DensityError(f"grid density: values[{j}, {i}] = {float(values[j, i])!r}; φ must be finite and >= 0")
    return _Grid(xs, ys, values)


def density_from_spec(spec) -> Density:
    """Build φ from a common.files.specs.DensitySpec (UniformDensity | GaussianDensity) or None (uniform)."""
    if spec is None:
        return UNIFORM
    kind = getattr(spec, "kind", None)
    if kind == "uniform":
        return UNIFORM
    if kind == "gaussian":
        return gaussian_mixture([(b.mean, b.sigma, b.weight) for b in spec.bumps], base=spec.base)
    raise DensityError(f"density: unknown kind {kind!r} (expected 'uniform' or 'gaussian')")


UNIFORM: Density = _Uniform(1.0)


# ---------------------------------------------------------------------------------------
# Quadrature helpers (pure numpy/shapely).

def _as_points(xy: np.ndarray) -> np.ndarray:
    xy = np.asarray(xy, dtype=float)
    if xy.ndim == 1 and xy.shape == (2,):
        xy = xy[None, :]
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise DensityError(f"density: points must have shape (k, 2), got {xy.shape}")
    return xy


def _triangles_many(geoms: Sequence[BaseGeometry | None]) -> tuple[np.ndarray, np.ndarray]:
    """Triangles (k, 3, 2) of several geometries in one vectorised triangulation, and the index
    (k,) of the geometry each triangle belongs to."""
    polys, owner = [], []
    for g_idx, g in enumerate(geoms):
        if g is None:
            continue
        parts = _polygons(g)
        polys.extend(parts)
        owner.extend([g_idx] * len(parts))
    if not polys:
        return np.zeros((0, 3, 2)), np.zeros(0, dtype=int)
    tri_colls = shapely.constrained_delaunay_triangles(np.array(polys, dtype=object))
    tris, which = shapely.get_parts(tri_colls, return_index=True)
    if len(tris) == 0:
        return np.zeros((0, 3, 2)), np.zeros(0, dtype=int)
    coords = shapely.get_coordinates(tris)
    return coords.reshape(len(tris), 4, 2)[:, :3, :], np.asarray(owner, dtype=int)[which]


def _polygons(geom: BaseGeometry) -> list:
    """The non-empty Polygon parts of any geometry (collections flattened, lines/points dropped)."""
    if geom.is_empty:
        return []
    if geom.geom_type == "Polygon":
        return [geom] if geom.area > 0 else []
    if geom.geom_type in ("MultiPolygon", "GeometryCollection"):
        return [p for part in shapely.get_parts(geom) for p in _polygons(part)]
    return []


def _tri_area(tris: np.ndarray) -> np.ndarray:
    e1 = tris[:, 1] - tris[:, 0]
    e2 = tris[:, 2] - tris[:, 0]
    return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def _gauss(phi: Density, tris: np.ndarray) -> np.ndarray:
    """Degree-5 rule per triangle: (k,) integrals."""
    pts = (np.swapaxes(tris, 1, 2) @ _GAUSS_BARY.T).swapaxes(1, 2).reshape(-1, 2)  # (k*7, 2)
    vals = phi(pts).reshape(len(tris), len(_GAUSS_W))
    return _tri_area(tris) * (vals @ _GAUSS_W)


def _split4(tris: np.ndarray) -> np.ndarray:
    """Each triangle -> 4 congruent children via edge midpoints: (4k, 3, 2), children of t at 4t..4t+3."""
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
    kids = np.stack(
        [np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1), np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)],
        axis=1,
    )
    return kids.reshape(-1, 3, 2)


def _presplit(tris: np.ndarray, owner: np.ndarray, length_scale: float | None) -> tuple[np.ndarray, np.ndarray]:
    if length_scale is None:
        return tris, owner
    target = length_scale  # edges no longer than one feature size: a bump spans >= ~4 triangles
    for _ in range(_MAX_LEVELS):
        edge = np.max(np.linalg.norm(tris - np.roll(tris, 1, axis=1), axis=2), axis=1)
        big = edge > target
        if not big.any() or len(tris) + 3 * int(big.sum()) > _MAX_TRIANGLES // 8:
            break
        tris = np.concatenate([tris[~big], _split4(tris[big])])
        owner = np.concatenate([owner[~big], np.repeat(owner[big], 4)])
    return tris, owner


def _adaptive_integrals(
    phi: Density, tris: np.ndarray, owner: np.ndarray, n: int, rtol: float, length_scale: float | None
) -> np.ndarray:
    """∫ φ over the union of each owner's triangles, (n,): refined together, budget per owner."""
    totals = np.zeros(n)
    if len(tris) == 0:
        return totals
    tris, owner = _presplit(tris, owner, length_scale)
    area_owner = np.bincount(owner, weights=_tri_area(tris), minlength=n)
    coarse = _gauss(phi, tris)
    scale_owner = np.maximum(np.abs(np.bincount(owner, weights=coarse, minlength=n)), 1e-300)
    # Coordinates carry rounding of ~1e-16 of their magnitude, so a sliver's area (and any rule's
    # value on it) is only known to ~1e-16·extent² per triangle: never refine below that.
    extent2 = float(np.ptp(tris.reshape(-1, 2), axis=0).max() + np.abs(tris).max()) ** 2
    for _ in range(_MAX_LEVELS):
        kids = _split4(tris)
        kid_vals = _gauss(phi, kids).reshape(-1, 4)
        fine = kid_vals.sum(1)
        # Each triangle may spend its owner's error budget in proportion to its area.
        area_t = _tri_area(tris)
        mean_phi = np.abs(coarse) / np.maximum(area_t, 1e-300)
        share = area_t / np.maximum(area_owner[owner], 1e-300)
        budget = rtol * scale_owner[owner] * share + 1e-13 * extent2 * mean_phi
        done = np.abs(fine - coarse) <= budget
        if done.all() or len(kids) > _MAX_TRIANGLES:
            return totals + np.bincount(owner, weights=fine, minlength=n)
        totals += np.bincount(owner[done], weights=fine[done], minlength=n)
        keep = ~done
        tris = kids.reshape(-1, 4, 3, 2)[keep].reshape(-1, 3, 2)
        coarse = kid_vals[keep].reshape(-1)
        owner = np.repeat(owner[keep], 4)
    return totals + np.bincount(owner, weights=coarse, minlength=n)
