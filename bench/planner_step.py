#!/usr/bin/env python3
"""Benchmark one planner step: all cells, the laws and the region constraint, per scheme.

    .venv/bin/python bench/planner_step.py            # full table (several minutes on 2 cores)
    .venv/bin/python bench/planner_step.py --quick    # smoke run: small n, few repeats

For each scheme and team size n it times
  core      common.coverage.laws.coverage_step + common.coverage.laws.constrain_step (neighbour pruning, exact arcs)
  baseline  the chapter authors' method: every cell clipped with shapely against every other
            agent's polygonised boundary (power half-planes, AWGV hyperbola branches, the other
            anisotropic patterns), then the laws summed over the polygon edges that lie on the
            agent's sensing boundary (and, for AWGV, on the hyperbolic arcs), then the constraint.
and prints the fastest of the repeats of each (load on a shared machine only adds time, so the
minimum estimates the cost; the core's median is printed too), their ratio, and how far the two
laws agree.

The team: the chapter's region scaled by sqrt(n / 8) so the sensing patterns roughly cover it
(disks with heterogeneous radii 0.15-0.22 m, uncertainty 0.01-0.03 m for AWGV; ellipses with
semi-axes 0.24-0.34 m by 0.09-0.12 m for the anisotropic scheme), positions drawn uniformly in
the region with a fixed seed. Where the baseline's n² clipping would take minutes (n above
--baseline-full, default 128), it clips the cells of --baseline-sample agents (default 16)
against all n - 1 others and scales the time by n / sample; the table marks those rows.

This is a script that prints a table, not a test: timings depend on the machine and its load.
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Polygon

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.coverage.region import CHAPTER_REGION_VERTICES, Region, make_region  # noqa: E402
from common.coverage.types import SCHEMES  # noqa: E402

CIRCLE_SEGMENTS = 64      # vertices of a polygonised sensing circle in the baseline
BRANCH_POINTS = 64        # vertices of a polygonised hyperbola branch in the baseline
ELLIPSE_SEGMENTS = 64


# ---------------------------------------------------------------------------------------------
# The benchmark team
# ---------------------------------------------------------------------------------------------

def make_team(n: int, scheme: str, seed: int = 7):
    """(Region, positions (n,2), headings (n,), radii (n,), uncertainty (n,), ellipses (n,2) a,b)."""
    scale = math.sqrt(n / 8.0)
    region = make_region((np.asarray(CHAPTER_REGION_VERTICES) * scale).tolist())
    rng = np.random.default_rng(seed + n)
    radii = rng.uniform(0.15, 0.22, n)
    uncertainty = rng.uniform(0.01, 0.03, n) if scheme == "awgv" else np.zeros(n)
    ellipses = np.stack([rng.uniform(0.24, 0.34, n), rng.uniform(0.09, 0.12, n)], axis=1)
    headings = rng.uniform(-math.pi, math.pi, n)
    shrunk = region.shrunk(float(uncertainty.max(initial=0.0)) + 1e-3)
    x0, y0, x1, y1 = shrunk.bounds
    positions = []
    while len(positions) < n:
        p = rng.uniform([x0, y0], [x1, y1])
        if shrunk.contains(shapely.Point(p)):
            positions.append(p)
    return region, np.array(positions), headings, radii, uncertainty, ellipses


def core_agents(scheme, positions, headings, radii, uncertainty, ellipses):
    from common.coverage.types import Agent
    from common.coverage.patterns import ellipse

    agents = []
    for k in range(len(positions)):
        pattern = ellipse(float(ellipses[k, 0]), float(ellipses[k, 1])) if scheme == "anisotropic" else None
        agents.append(Agent(id=f"a{k}", position=(float(positions[k, 0]), float(positions[k, 1])),
                            heading=float(headings[k]), sensing_radius=float(radii[k]),
                            uncertainty=float(uncertainty[k]), pattern=pattern))
    return agents


def core_step(scheme, region, agents, dt=0.05):
    """One planner step with the core: cells, laws, objective, then the constraint (17)."""
    from common.coverage.laws import constrain_step, coverage_step

    state = coverage_step(scheme, region, agents)
    new_positions = constrain_step(region, agents, np.asarray(state.u), dt)
    cell_geometry(state)
    return state, new_positions


def cell_geometry(state):
    """The cells' geometry the planner publishes every step: the disk schemes' vertex arrays
    (`cells.rings()`, which the planner sends; shapely polygons only for cells that are not one
    star-shaped ring), or the shapely cells of the anisotropic scheme."""
    rings = getattr(state.cells, "rings", None)
    return rings() if rings is not None else len(state.cells)


# ---------------------------------------------------------------------------------------------
# Baseline: clip every cell against every other agent's polygonised boundary
# ---------------------------------------------------------------------------------------------

def _circle(center, radius, segments=CIRCLE_SEGMENTS) -> Polygon:
    t = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    return Polygon(np.c_[center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)])


def _ellipse(center, heading, a, b, segments=ELLIPSE_SEGMENTS) -> Polygon:
    t = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    x, y = a * np.cos(t), b * np.sin(t)
    c, s = math.cos(heading), math.sin(heading)
    return Polygon(np.c_[center[0] + c * x - s * y, center[1] + s * x + c * y])


def _halfplane(normal, offset, reach, centre) -> Polygon:
    """{q : normal·q <= offset} as a big polygon (side `reach` around `centre`)."""
    norm = float(np.linalg.norm(normal))
    n = np.asarray(normal, float) / norm
    t = np.array([-n[1], n[0]])
    foot = centre + (offset / norm - centre @ n) * n   # closest point of the line to `centre`
    return Polygon([foot + reach * t, foot - reach * t, foot - reach * t - reach * n, foot + reach * t - reach * n])


def _branch(qi, qj, a, reach) -> Polygon | None:
    """H_ij = {q : ‖q − q_j‖ − ‖q − q_i‖ ≥ 2a} polygonised; None = whole plane, empty Polygon = empty."""
    d = np.asarray(qi, float) - np.asarray(qj, float)
    c = 0.5 * float(np.linalg.norm(d))
    if c == 0.0:
        return None if a <= 0 else Polygon()
    if a >= c:
        return Polygon()
    if a <= -c:
        return None
    e = d / (2 * c)
    f = np.array([-e[1], e[0]])
    centre = 0.5 * (np.asarray(qi, float) + np.asarray(qj, float))
    b = math.sqrt(c * c - a * a)
    big_t = math.asinh(reach / b)
    t = np.linspace(-big_t, big_t, BRANCH_POINTS)
    x, y = a * np.cosh(t), b * np.sinh(t)
    far = max(float(x.max()), 0.0) + reach
    local = np.vstack([np.c_[x, y], [[far, y[-1]], [far, y[0]]]])
    return Polygon(centre + local[:, :1] * e + local[:, 1:] * f)


def _edges(geom):
    """(m, 2) start points and (m, 2) end points of every ring edge of an area geometry."""
    starts, ends = [], []
    for poly in shapely.get_parts(geom):
        if poly.geom_type != "Polygon" or poly.is_empty:
            continue
        for ring in [poly.exterior, *poly.interiors]:
            xy = np.asarray(ring.coords)
            starts.append(xy[:-1]); ends.append(xy[1:])
    if not starts:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.vstack(starts), np.vstack(ends)


def _outward(geom):
    """Edge midpoints, lengths and outward unit normals (shapely orients exteriors CCW after orient)."""
    geom = shapely.geometry.polygon.orient(geom, 1.0) if geom.geom_type == "Polygon" else \
        shapely.MultiPolygon([shapely.geometry.polygon.orient(p, 1.0) for p in shapely.get_parts(geom)
                              if p.geom_type == "Polygon" and not p.is_empty])
    s, e = _edges(geom)
    d = e - s
    length = np.linalg.norm(d, axis=1)
    keep = length > 0
    s, d, length = s[keep], d[keep], length[keep]
    normal = np.c_[d[:, 1], -d[:, 0]] / length[:, None]
    return s + 0.5 * d, length, normal


def _on_circle(mid, centre, radius, segments=CIRCLE_SEGMENTS):
    """Edges of a clipped polygonised circle: their midpoints lie between R cos(π/N) and R."""
    r = np.linalg.norm(mid - centre, axis=1)
    return r >= radius * math.cos(math.pi / segments) * (1 - 1e-9)


def baseline_power(region: Region, q, radii, agents_subset):
    reach = 4.0 * region.diameter
    centre = np.asarray(region.polygon.centroid.coords[0])
    cells, u = {}, {}
    for i in agents_subset:
        cell = region.polygon.intersection(_circle(q[i], radii[i]))
        for j in range(len(q)):
            if j == i:
                continue
            normal = 2.0 * (q[j] - q[i])
            offset = q[j] @ q[j] - q[i] @ q[i] - radii[j] ** 2 + radii[i] ** 2
            cell = cell.intersection(_halfplane(normal, offset, reach, centre))
        cells[i] = cell
        mid, length, normal = _outward(cell)
        on = _on_circle(mid, q[i], radii[i])
        u[i] = (normal[on] * length[on, None]).sum(axis=0)
    return cells, u


def baseline_awgv(region: Region, q, radii, r, agents_subset):
    reach = 4.0 * region.diameter
    rg = radii - r
    cells = {}
    for i in range(len(q)) if agents_subset is None else agents_subset:
        cell = region.polygon.intersection(_circle(q[i], rg[i]))
        for j in range(len(q)):
            if j == i or cell.is_empty:
                continue
            a = 0.5 * (r[i] + r[j] - rg[i] + rg[j])
            h = _branch(q[i], q[j], a, reach)
            if h is not None:
                cell = cell.intersection(h)
        cells[i] = cell
    # Laws: arc term of each cell, plus the hyperbolic terms of i's own cell and of the cells
    # that i's branches bound (μ_i^i, μ_i^j), found by testing each edge against every pair.
    u = {i: np.zeros(2) for i in cells}
    for k, cell in cells.items():
        if cell.is_empty:
            continue
        mid, length, normal = _outward(cell)
        on = _on_circle(mid, q[k], rg[k])
        if k in u:
            u[k] += (normal[on] * length[on, None]).sum(axis=0)
        rest = ~on & (shapely.distance(shapely.points(mid), region.polygon.exterior) > 1e-9)
        if not rest.any():
            continue
        m, ln = mid[rest], length[rest]
        dk = np.linalg.norm(m - q[k], axis=1)                      # (m,)
        dj = np.linalg.norm(m[:, None, :] - q[None, :, :], axis=2)  # (m, n)
        a = 0.5 * (r[k] + r - rg[k] + rg)                           # a_kj for every j
        f = dj - dk[:, None] - 2 * a[None, :]
        f[:, k] = np.inf
        j_of = np.argmin(np.abs(f), axis=1)                         # which branch bounds the edge
        uk = (m - q[k]) / dk[:, None]
        uj = (m - q[j_of]) / dj[np.arange(len(m)), j_of][:, None]
        grad = np.linalg.norm(uk - uj, axis=1)
        if k in u:
            u[k] += ((uk / grad[:, None]) * ln[:, None]).sum(axis=0)  # own cell moves with q_k
        for jj in np.unique(j_of):
            if jj in u:
                sel = j_of == jj
                u[jj] += ((-uj[sel] / grad[sel, None]) * ln[sel, None]).sum(axis=0)  # ∂f_kj/∂q_j = −u_j
    return cells, u


def baseline_anisotropic(region: Region, q, headings, ellipses, agents_subset):
    shapes = [_ellipse(q[k], headings[k], ellipses[k, 0], ellipses[k, 1]) for k in range(len(q))]
    cells, u, omega = {}, {}, {}
    for i in agents_subset:
        cell = region.polygon.intersection(shapes[i])
        for j in range(len(q)):
            if j != i and not cell.is_empty:
                cell = cell.difference(shapes[j])
        cells[i] = cell
        if cell.is_empty:
            u[i], omega[i] = np.zeros(2), 0.0
            continue
        mid, length, normal = _outward(cell)
        on = shapely.distance(shapely.points(mid), shapes[i].exterior) < 1e-9 * max(ellipses[i, 0], 1e-9)
        # midpoints of sub-edges of the ellipse's own edges lie on its polygon boundary exactly
        u[i] = (normal[on] * length[on, None]).sum(axis=0)
        rel = mid[on] - q[i]
        perp = np.c_[-rel[:, 1], rel[:, 0]]  # R(π/2)(q − q_i)
        omega[i] = float(((normal[on] * perp).sum(axis=1) * length[on]).sum())
    return cells, u, omega


def baseline_constraint(region: Region, q, u, r, dt, agents_subset):
    out = {}
    for i in agents_subset:
        target = shapely.Point(q[i] + dt * u.get(i, np.zeros(2)))
        allowed = region.shrunk(float(r[i]))
        if not allowed.contains(target):
            target = shapely.ops.nearest_points(allowed.exterior, target)[0]
        out[i] = (target.x, target.y)
    return out


def baseline_step(scheme, region, team, subset):
    q, headings, radii, r, ellipses = team
    if scheme == "power":
        cells, u = baseline_power(region, q, radii, subset)
    elif scheme == "awgv":
        cells, u = baseline_awgv(region, q, radii, r, subset)
    else:
        cells, u, _ = baseline_anisotropic(region, q, headings, ellipses, subset)
    baseline_constraint(region, q, u, r, 0.05, subset)
    return cells, u


# ---------------------------------------------------------------------------------------------
# Timing
# ---------------------------------------------------------------------------------------------

CLOCK = time.perf_counter  # --clock cpu: time.thread_time (this thread's CPU time, not wall)


def timed(fn, *, budget: float, min_repeats: int = 3, max_repeats: int = 200) -> tuple[float, float]:
    """(median, min) time of fn() in seconds (CLOCK) over repeats filling about `budget`
    wall seconds.

    On a shared machine the minimum is the better estimate of the cost itself (load only
    ever adds time); the median shows what a busy machine gives.  With every core taken by
    other work even the minimum is mostly waiting for a core: --clock cpu then counts only the
    CPU time this thread got (still somewhat inflated by the contention for caches)."""
    times = []
    start = time.perf_counter()
    while len(times) < max_repeats:
        t0 = CLOCK()
        fn()
        times.append(CLOCK() - t0)
        if len(times) >= min_repeats and time.perf_counter() - start > budget:
            break
    return statistics.median(times), min(times)


def run(schemes, sizes, *, budget, baseline_full, baseline_sample, baseline_max):
    import shapely.ops  # noqa: F401  (nearest_points for the baseline's constraint)

    rows = []
    for scheme in schemes:
        for n in sizes:
            region, q, headings, radii, r, ellipses = make_team(n, scheme)
            agents = core_agents(scheme, q, headings, radii, r, ellipses)
            core_step(scheme, region, agents)  # warm-up (imports, caches)
            t_median, t_core = timed(lambda: core_step(scheme, region, agents), budget=budget)
            state, _ = core_step(scheme, region, agents)
            t_base, note, agree = None, "", ""
            if n <= baseline_max:
                sampled = n > baseline_full
                subset = list(range(n)) if not sampled else \
                    sorted(np.random.default_rng(n).choice(n, baseline_sample, replace=False).tolist())
                team = (q, headings, radii, r, ellipses)
                # (sampled AWGV rows time the sample's cells and laws; the μ_i^j terms of cells
                # outside the sample are then missing, a small part of the work)
                _, t_one = timed(lambda: baseline_step(scheme, region, team, subset), budget=budget,
                                 min_repeats=2, max_repeats=3)
                t_base = t_one * (n / len(subset))
                note = f"sampled {len(subset)}" if sampled else ""
                if not sampled:
                    _, u_base = baseline_step(scheme, region, team, subset)
                    ub = np.array([u_base[k] for k in range(n)])
                    uc = np.asarray(state.u, dtype=float) / np.array([a.gain for a in agents])[:, None]
                    scale = max(float(np.abs(uc).max()), 1e-12)
                    agree = f"{float(np.abs(ub - uc).max()) / scale:.1e}"
            rows.append((scheme, n, t_core, t_base, note, agree, t_median))
            base_txt = f"{t_base * 1e3:13.2f}" if t_base is not None else f"{'-':>13}"
            ratio = f"{t_base / t_core:7.1f}" if t_base is not None else f"{'-':>7}"
            agree = agree or "-"
            print(f"| {scheme:<11} | {n:>5} | {t_core * 1e3:10.2f} | {t_median * 1e3:12.2f} | {base_txt} | {ratio} "
                  f"| {agree:>9} | {note:<11} |", flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: n = 3, 8, 32, short budgets")
    ap.add_argument("--schemes", default="power,awgv,anisotropic")
    ap.add_argument("--sizes", default=None, help="comma-separated n (default 3,8,32,100,128,512,1024)")
    ap.add_argument("--budget", type=float, default=None, help="seconds of repeats per measurement")
    ap.add_argument("--baseline-full", type=int, default=128, help="largest n whose baseline clips all n cells")
    ap.add_argument("--baseline-sample", type=int, default=16, help="cells the baseline clips above that n")
    ap.add_argument("--baseline-max", type=int, default=1024, help="no baseline above this n")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="wall time (default), or this thread's CPU time (a machine whose cores are all busy)")
    args = ap.parse_args(argv)
    global CLOCK
    CLOCK = time.thread_time if args.clock == "cpu" else time.perf_counter
    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else \
        ([3, 8, 32] if args.quick else [3, 8, 32, 100, 128, 512, 1024])
    budget = args.budget if args.budget is not None else (0.2 if args.quick else 1.0)
    schemes = [s.strip() for s in args.schemes.split(",") if s.strip()]
    for s in schemes:
        if s not in SCHEMES:
            ap.error(f"--schemes: unknown scheme {s!r}")
    import os

    print(f"planner step = all cells + laws + constraint; {args.clock} time; numpy {np.__version__}, "
          f"shapely {shapely.__version__}; python {sys.version.split()[0]}; {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f} at the start")
    print("| scheme      |     n |  core (ms) | core median  | baseline (ms) |   ratio |  law diff | baseline    |")
    print("|-------------|------:|-----------:|-------------:|--------------:|--------:|----------:|-------------|")
    rows = run(schemes, sizes, budget=budget, baseline_full=args.baseline_full,
               baseline_sample=args.baseline_sample, baseline_max=args.baseline_max)
    targets = {3: 0.5, 8: 1.0, 100: 10.0, 1000: 100.0, 1024: 100.0}  # issue 16, AWGV and power (ms)
    checks = []
    for scheme, n, t_core, t_base, *_ in rows:
        if scheme in ("awgv", "power") and n in targets:
            ok = t_core * 1e3 <= targets[n]
            checks.append(f"{scheme} n={n}: {t_core * 1e3:.2f} ms (target <= {targets[n]:g} ms) {'met' if ok else 'NOT met'}")
        if n == 128 and t_base is not None:
            ok = t_base / t_core >= 20
            checks.append(f"{scheme} n=128: {t_base / t_core:.1f}x faster than the baseline "
                          f"(target >= 20x) {'met' if ok else 'NOT met'}")
    for c in checks:
        print(c)
    print(f"load average {os.getloadavg()[0]:.1f} at the end")
    print("core and baseline = fastest of the repeats, core median = median of the same repeats (ms); "
          "ratio = baseline / core.")
    print("law diff = max |u_baseline - u_core| / max |u_core| (gains removed); the baseline's circles "
          f"have {CIRCLE_SEGMENTS} vertices, its hyperbola branches {BRANCH_POINTS}.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
