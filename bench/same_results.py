#!/usr/bin/env python3
"""Whether this tree's disk-scheme core gives the same results as another tree's, byte for byte:
the check every AWGV speed round runs against main before a commit (docs/benchmarks.md).

    git -C /work/main archive main common bench | tar -x -C /tmp/main-tree
    .venv/bin/python bench/same_results.py /tmp/main-tree          # that tree against this one

For 260 teams — bench/planner_step.py's benchmark teams of both disk schemes, n = 1–12, 16, 24,
32, seeds 7 / 11 / 23 / 31, spread and squeezed ×0.3 about their centre (240), and 20 with a
Gaussian φ (n = 2, 3, 5, 8, 20, seeds 7 / 11) — each tree's core (its own common/, in a child
process) computes the laws u, the masses, H, H_r, H_a, the neighbour lists, the positions after
constrain_step (dt = 0.05 s) and the published rings (`cells.rings()`), and with the Gaussian φ
the r-limited polygons of all cells and of cell 0 alone.  Prints the teams that differ in any
byte (tobytes: signed zeros count) and exits 1 if any does.  About 1 min per tree.  A script
that prints a verdict, not a test.
"""
from __future__ import annotations

import pickle
import subprocess
import sys
import tempfile
from pathlib import Path


def _dump(root: str, out: str) -> None:
    sys.path.insert(0, str(Path(root) / "bench"))
    sys.path.insert(0, root)
    import numpy as np
    import planner_step as ps  # the tree's own bench module, hence its own core
    import shapely
    from common.coverage.density import gaussian_mixture
    from common.coverage.disk.cells import disk_cells
    from common.coverage.laws import constrain_step, coverage_step

    def rings(state):
        return [[(np.array(ext), [np.array(x) for x in holes], area) for ext, holes, area in cell]
                for cell in state.cells.rings()]

    teams = {}
    for scheme in ("awgv", "power"):
        for n in list(range(1, 13)) + [16, 24, 32]:
            for seed in (7, 11, 23, 31):
                for squeeze in (1.0, 0.3):
                    region, q, h, R, r, e = ps.make_team(n, scheme, seed)
                    if squeeze != 1.0:
                        c = q.mean(axis=0)
                        q = c + (q - c) * squeeze
                    agents = ps.core_agents(scheme, q, h, R, r, e)
                    st = coverage_step(scheme, region, agents)
                    teams[(scheme, n, seed, squeeze)] = dict(
                        u=np.array(st.u), mass=np.array(st.cell_mass), H=st.H, Hr=st.Hr, Ha=st.Ha,
                        nb=st.neighbours, newp=np.array(constrain_step(region, agents, np.asarray(st.u), 0.05)),
                        rings=rings(st))
    phi = gaussian_mixture([((0.2, 0.1), 0.3, 1.0)], base=0.1)
    for scheme in ("awgv", "power"):
        for n in (2, 3, 5, 8, 20):
            for seed in (7, 11):
                region, q, h, R, r, e = ps.make_team(n, scheme, seed)
                agents = ps.core_agents(scheme, q, h, R, r, e)
                st = coverage_step(scheme, region, agents, phi)
                cells = disk_cells(scheme, region, agents, limited=True, samples=8)
                polys = [shapely.get_coordinates(g) for g in cells.polygons()]
                polys += [shapely.get_coordinates(g) for g in cells.polygons(owners=[0])]
                teams[(scheme, n, seed, "phi")] = dict(
                    u=np.array(st.u), mass=np.array(st.cell_mass), H=st.H, Hr=st.Hr, Ha=st.Ha,
                    nb=st.neighbours, newp=np.concatenate(polys), rings=rings(st))
    with open(out, "wb") as f:
        pickle.dump(teams, f)


def _differences(a: dict, b: dict) -> list:
    import numpy as np

    def same(x, y) -> bool:
        x, y = np.asarray(x), np.asarray(y)
        return x.shape == y.shape and x.dtype == y.dtype and x.tobytes() == y.tobytes()

    bad = []
    for key, x in a.items():
        y = b.get(key)
        if y is None:
            bad.append((key, "missing"))
            continue
        for f in ("u", "mass", "newp", "H", "Hr", "Ha"):
            if not same(x[f], y[f]):
                bad.append((key, f))
        if x["nb"] != y["nb"]:
            bad.append((key, "neighbours"))
        if len(x["rings"]) != len(y["rings"]) or any(
                len(cx) != len(cy) or any(not same(e1, e2) or not same(a1, a2) or len(h1) != len(h2)
                                          or not all(same(p, q) for p, q in zip(h1, h2))
                                          for (e1, h1, a1), (e2, h2, a2) in zip(cx, cy))
                for cx, cy in zip(x["rings"], y["rings"])):
            bad.append((key, "rings"))
    return bad


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) == 3 and args[0] == "--dump":
        _dump(args[1], args[2])
        return 0
    if len(args) != 1:
        print(__doc__)
        return 2
    here = str(Path(__file__).resolve().parent.parent)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, root in enumerate((str(Path(args[0]).resolve()), here)):
            out = str(Path(tmp) / f"{k}.pkl")
            subprocess.run([sys.executable, __file__, "--dump", root, out], check=True)
            with open(out, "rb") as f:
                results.append(pickle.load(f))
    bad = _differences(*results)
    print(f"{len(results[0])} teams: " + ("the same, byte for byte" if not bad else
                                         f"{len(bad)} differ, e.g. {bad[:8]}"))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
