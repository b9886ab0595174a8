"""The chapter's four-panel coverage figure, drawn with matplotlib (Agg, no display needed).

(a) initial configuration: region, cells filled in colour with solid black outlines, agent
positions as black dots, sensing boundaries dashed, uncertainty circles solid, headings as
arrows; (b) trajectories, initial positions as dots and final ones as circles; (c) final
configuration; (d) H_a (solid blue) and H_r (dashed red) over time.

Every function takes plain data (a Region, shapely geometries, arrays of poses and metrics), so
`simulate`, the loopback lab and `analyze` draw their runs with the same code. Units: metres,
radians, seconds, floor frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import shapely  # noqa: E402
from matplotlib.patches import Circle, PathPatch  # noqa: E402
from matplotlib.path import Path as MplPath  # noqa: E402
from shapely.geometry.base import BaseGeometry  # noqa: E402

from common.coverage.disk import disk_polygon  # noqa: E402
from common.coverage.region import Region  # noqa: E402


@dataclass
class Configuration:
    """What one configuration panel shows, all in the floor frame (m, rad).

    positions (n, 2); headings (n,) or None (no arrows); cells: one shapely geometry per agent
    (any of Polygon, MultiPolygon, GeometryCollection, empty); sensing: one boundary geometry
    per agent (the placed sensing pattern S_i, drawn dashed) or None; uncertainty (n,) radii r_i
    (circles drawn where r_i > 0) or None; common_region: W_c (anisotropic) drawn hatched grey."""

    positions: np.ndarray
    cells: Sequence[BaseGeometry]
    sensing: Sequence[BaseGeometry] | None = None
    headings: np.ndarray | None = None
    uncertainty: np.ndarray | None = None
    common_region: BaseGeometry | None = None


def agent_colours(n: int) -> list:
    """n distinct, light fill colours (tab20 then hsv for large teams)."""
    cmap = plt.get_cmap("tab20" if n <= 20 else "hsv")
    return [cmap(k % 20 if n <= 20 else k / max(n, 1)) for k in range(n)]


def _rings_path(geom: BaseGeometry) -> MplPath | None:
    """A matplotlib path of every polygon in `geom` (holes included), or None when it has no area."""
    vertices, codes = [], []
    for poly in shapely.get_parts(shapely.get_parts(geom)):
        if poly.geom_type == "GeometryCollection" or poly.geom_type == "MultiPolygon":
            sub = _rings_path(poly)
            if sub is not None:
                vertices.extend(sub.vertices); codes.extend(sub.codes)
            continue
        if poly.geom_type != "Polygon" or poly.is_empty:
            continue
        for ring in [poly.exterior, *poly.interiors]:
            xy = np.asarray(ring.coords)
            if len(xy) < 3:
                continue
            vertices.extend(xy)
            codes.extend([MplPath.MOVETO] + [MplPath.LINETO] * (len(xy) - 2) + [MplPath.CLOSEPOLY])
    if not vertices:
        return None
    return MplPath(np.asarray(vertices), codes)


def draw_geometry(ax, geom: BaseGeometry, **style) -> None:
    """Fill/outline an area geometry of any type (holes and several pieces included)."""
    if geom is None or geom.is_empty:
        return
    path = _rings_path(geom)
    if path is not None:
        ax.add_patch(PathPatch(path, **style))


def draw_boundary(ax, geom: BaseGeometry, **style) -> None:
    """Draw only the boundary lines of an area geometry (e.g. a dashed sensing pattern)."""
    if geom is None or geom.is_empty:
        return
    for line in shapely.get_parts(shapely.boundary(geom)):
        for part in shapely.get_parts(line):
            xy = np.asarray(part.coords)
            if len(xy) >= 2:
                ax.plot(xy[:, 0], xy[:, 1], **style)


def draw_region(ax, region: Region) -> None:
    """Ω's boundary in solid black, equal axes with a small margin."""
    v = np.vstack([region.vertices, region.vertices[:1]])
    ax.plot(v[:, 0], v[:, 1], color="black", linewidth=1.5)
    x0, y0, x1, y1 = region.bounds
    pad = 0.05 * max(x1 - x0, y1 - y0)
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def draw_density(ax, region: Region, density, resolution: int = 160) -> None:
    """φ as grey shading over Ω (darker = more important); nothing for a uniform φ."""
    if density is None or getattr(density, "is_uniform", False):
        return
    x0, y0, x1, y1 = region.bounds
    xs, ys = np.linspace(x0, x1, resolution), np.linspace(y0, y1, resolution)
    gx, gy = np.meshgrid(xs, ys)
    values = np.asarray(density(np.c_[gx.ravel(), gy.ravel()]), dtype=float).reshape(gx.shape)
    inside = shapely.contains_xy(region.polygon, gx, gy)
    ax.imshow(np.where(inside, values, np.nan), extent=(x0, x1, y0, y1), origin="lower", cmap="Greys",
              alpha=0.6, zorder=0, interpolation="bilinear")


def draw_configuration(ax, region: Region, config: Configuration, *, title: str = "", density=None) -> None:
    """One configuration panel: φ shading (non-uniform), filled cells, dashed sensing boundaries,
    uncertainty circles, poses."""
    draw_density(ax, region, density)
    n = len(config.positions)
    colours = agent_colours(n)
    if config.common_region is not None:
        draw_geometry(ax, config.common_region, facecolor="0.85", edgecolor="0.5", linewidth=0.5, hatch="//")
    for k, cell in enumerate(config.cells):
        draw_geometry(ax, cell, facecolor=colours[k], edgecolor="black", linewidth=1.0, alpha=0.8)
    if config.sensing is not None:
        for shape in config.sensing:
            draw_boundary(ax, shape, color="black", linestyle="--", linewidth=0.8)
    if config.uncertainty is not None:
        for (x, y), r in zip(config.positions, config.uncertainty):
            if r > 0:
                ax.add_patch(Circle((x, y), r, fill=False, edgecolor="black", linewidth=0.8))
    pos = np.asarray(config.positions, dtype=float).reshape(-1, 2)
    ax.plot(pos[:, 0], pos[:, 1], "k.", markersize=6)
    if config.headings is not None:
        x0, y0, x1, y1 = region.bounds
        length = 0.06 * max(x1 - x0, y1 - y0)
        h = np.asarray(config.headings, dtype=float)
        ax.quiver(pos[:, 0], pos[:, 1], np.cos(h) * length, np.sin(h) * length, angles="xy",
                  scale_units="xy", scale=1, color="black", width=0.004)
    draw_region(ax, region)
    if title:
        ax.set_title(title)


def draw_trajectories(ax, region: Region, trajectory: np.ndarray, *, title: str = "Trajectories",
                      colour: str | None = None, label: str | None = None) -> None:
    """Paths of every agent: trajectory (T, n, ≥2) positions (m); dots at the start, circles at the end.

    `colour` draws every path in one colour (e.g. experiment vs simulation); None gives each agent its own."""
    traj = np.asarray(trajectory, dtype=float)
    n = traj.shape[1]
    colours = agent_colours(n)
    for k in range(n):
        c = colour or colours[k]
        ax.plot(traj[:, k, 0], traj[:, k, 1], color=c, linewidth=1.2, label=label if k == 0 else None)
        ax.plot(traj[0, k, 0], traj[0, k, 1], ".", color="black", markersize=6)
        ax.plot(traj[-1, k, 0], traj[-1, k, 1], "o", markerfacecolor="none", markeredgecolor="black", markersize=6)
    draw_region(ax, region)
    if title:
        ax.set_title(title)
    if label:
        ax.legend(loc="best", fontsize="small")


def draw_metrics(ax, times: np.ndarray, Ha: np.ndarray | None, Hr: np.ndarray | None, *,
                 title: str = "Coverage metrics") -> None:
    """H_a in solid blue and H_r in dashed red (percent) against time (s), final values in the legend."""
    t = np.asarray(times, dtype=float)
    if Ha is not None and len(Ha):
        ax.plot(t, Ha, color="tab:blue", linestyle="-", label=f"H_a (final {float(Ha[-1]):.1f} %)")
    if Hr is not None and len(Hr):
        ax.plot(t, Hr, color="tab:red", linestyle="--", label=f"H_r (final {float(Hr[-1]):.1f} %)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("percent")
    ax.set_ylim(0, 105)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize="small")
    if title:
        ax.set_title(title)


def coverage_figure(
    path: str | Path,
    region: Region,
    trajectory: np.ndarray,
    initial: Configuration,
    final: Configuration,
    times: np.ndarray,
    Ha: np.ndarray | None,
    Hr: np.ndarray | None,
    *,
    title: str = "",
    dpi: int = 110,
    density=None,
) -> Path:
    """Write the chapter's four-panel figure to `path` (PNG) and return the path.

    trajectory (T, n, ≥2) positions over time (m); times (T',) s with the metrics Ha, Hr (percent);
    density: a non-uniform common.coverage.density.Density is shaded under the configurations."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 10))
    try:
        draw_configuration(axes[0, 0], region, initial, title="(a) Initial configuration", density=density)
        draw_trajectories(axes[0, 1], region, trajectory, title="(b) Trajectories")
        draw_configuration(axes[1, 0], region, final, title="(c) Final configuration", density=density)
        draw_metrics(axes[1, 1], times, Ha, Hr, title="(d) H_a and H_r over time")
        if title:
            fig.suptitle(title)
        fig.tight_layout()
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=dpi)
        return out
    finally:
        plt.close(fig)


def sensing_shapes(agents: Sequence, scheme: str) -> list[BaseGeometry]:
    """The placed sensing pattern S_i of each common.coverage.types.Agent (disk of R_i, or its pattern)."""
    shapes = []
    for agent in agents:
        if scheme == "anisotropic" and getattr(agent, "pattern", None) is not None:
            shapes.append(agent.pattern.placed(agent.position, agent.heading))
        else:
            shapes.append(disk_polygon(agent.position, agent.sensing_radius))
    return shapes


def configuration_of(agents: Sequence, state, scheme: str) -> Configuration:
    """A Configuration from common.coverage.types.Agent objects and their common.coverage.laws.CoverageState."""
    return Configuration(
        positions=np.array([a.position for a in agents], dtype=float).reshape(-1, 2),
        cells=list(state.cells),
        sensing=sensing_shapes(agents, scheme),
        headings=np.array([a.heading for a in agents], dtype=float) if scheme == "anisotropic" else None,
        uncertainty=np.array([a.uncertainty for a in agents], dtype=float) if scheme == "awgv" else None,
        common_region=getattr(state, "common_region", None),
    )


def simulation_figure(path: str | Path, result, *, title: str = "") -> Path:
    """The four-panel figure of a common.coverage.simulate.SimulationResult."""
    first = configuration_of(result.agents_at(result.state_steps[0]), result.states[0], result.scheme)
    last = configuration_of(result.agents_at(result.state_steps[-1]), result.states[-1], result.scheme)
    return coverage_figure(path, result.region, result.poses, first, last, result.times, result.Ha, result.Hr,
                           title=title, density=result.density)
