"""`covfleet evaluate | simulate | studies`: the coverage core on scenario files.

    covfleet evaluate SCENARIO.json [--json]      H, H_r, H_a and each agent's cell and raw laws
    covfleet simulate SCENARIO.json --out DIR     DIR/metrics.json and DIR/figure.png (four panels)
    covfleet studies [--out DIR]                  the chapter's studies beside its numbers
    covfleet sweep SWEEP.toml --out DIR [--jobs N] a parameter study: runs.csv and summary.png

Light module: numpy, shapely and matplotlib are imported inside the handlers.
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

from common.errors import UsageError

# The shipped studies and what the chapter reports for them (final H_a, H_r in percent).
# The lab experiment's H_a is the experiment's (98.95 %); the chapter prints no H_r for it.
STUDIES: list[tuple[str, str, float | None, float | None]] = [
    ("I", "study1_power.json", 90.0, 88.9),
    ("II", "study2_awgv.json", 94.0, 70.0),
    ("III", "study3_anisotropic.json", 91.3, 93.5),
    ("IV", "study4_inscribed_circles.json", 100.0, 35.2),
    ("lab", "lab_experiment.json", 98.95, None),
]


def default_scenario_dir() -> Path:
    """scenarios/ of the source tree (the package is installed editable)."""
    return Path(__file__).resolve().parents[2] / "scenarios"


def register(subparsers) -> None:
    p = subparsers.add_parser("evaluate", help="coverage objective, metrics and raw laws of a scenario's initial poses",
                              description="Evaluate a scenario at its initial poses: H, H_r, H_a, and per agent the "
                                          "φ-weighted area of its cell and the raw laws u, ω (with gains, before "
                                          "saturation or the region constraint).")
    p.add_argument("scenario", help="scenario JSON file")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.set_defaults(func=evaluate_command)

    p = subparsers.add_parser("simulate", help="integrate a scenario and write metrics.json and figure.png",
                              description="Integrate the scenario's coverage law with step dt until `steps` or "
                                          "until the laws vanish; write DIR/metrics.json and DIR/figure.png.")
    p.add_argument("scenario", help="scenario JSON file")
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument("--steps", type=int, default=None, help="override the scenario's step count")
    p.add_argument("--dt", type=float, default=None, help="override the scenario's step (s)")
    p.add_argument("--no-figure", action="store_true", help="write metrics.json only")
    p.set_defaults(func=simulate_command)

    p = subparsers.add_parser("studies", help="run the chapter's studies and compare with its numbers",
                              description="Run every shipped study (scenarios/study*.json and the lab experiment) "
                                          "and print final H_a/H_r beside the chapter's.")
    p.add_argument("--out", default=None, help="also write each study's metrics.json and figure.png under DIR/<name>/")
    p.add_argument("--scenarios", default=None, help="directory of the study files (default: the shipped scenarios/)")
    p.add_argument("--json", action="store_true", help="print the comparison as JSON")
    p.set_defaults(func=studies_command)

    p = subparsers.add_parser("sweep", help="simulate every combination of a sweep file's parameters, in parallel",
                              description="Run a base scenario once per combination of the sweep file's varied "
                                          "parameters (radii, uncertainties, gains, start-position seeds, scheme) "
                                          "on --jobs processes; write DIR/runs.csv (one row per run, written as "
                                          "each finishes) and DIR/summary.png. Run it again to resume: rows "
                                          "already in runs.csv are skipped. See docs/coverage.md.")
    p.add_argument("sweep", help="sweep TOML file")
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: the CPU count)")
    p.add_argument("--no-figure", action="store_true", help="write runs.csv only")
    p.set_defaults(func=_sweep_command)


def _sweep_command(args) -> int:
    from services.coverage.sweep import sweep_command

    return sweep_command(args)


def _load(path: str):
    from common.files.scenario import load_scenario

    scenario = load_scenario(path)
    return scenario


def evaluate_scenario(scenario) -> dict:
    """The `evaluate --json` document of a validated scenario (pure apart from the core's maths)."""
    from common.coverage.laws import coverage_step

    region, agents, density = scenario.build()
    state = coverage_step(scenario.scheme, region, agents, density)
    return {
        "scheme": scenario.scheme,
        "H": float(state.H),
        "Hr": float(state.Hr),
        "Ha": float(state.Ha),
        "agents": [
            {
                "id": agent.id,
                "cell_area": float(state.cell_mass[k]),
                "u": [float(state.u[k][0]), float(state.u[k][1])],
                "omega": float(state.omega[k]),
            }
            for k, agent in enumerate(agents)
        ],
    }


def evaluate_command(args) -> int:
    scenario = _load(args.scenario)
    doc = evaluate_scenario(scenario)
    if args.json:
        print(json.dumps(doc))
        return 0
    print(f"{args.scenario}: scheme {doc['scheme']}, {len(doc['agents'])} agents")
    print(f"H = {doc['H']:.6f}   H_r = {doc['Hr']:.2f} %   H_a = {doc['Ha']:.2f} %")
    if scenario.density.kind != "uniform":
        print("(H_a is only meaningful for a uniform density; H and H_r are φ-weighted)")
    print(f"{'agent':<10} {'cell area':>10} {'u_x (m/s)':>11} {'u_y (m/s)':>11} {'omega (rad/s)':>14}")
    for a in doc["agents"]:
        print(f"{a['id']:<10} {a['cell_area']:>10.5f} {a['u'][0]:>11.5f} {a['u'][1]:>11.5f} {a['omega']:>14.5f}")
    return 0


class ProgressBar:
    """A plain-text progress bar on a terminal's stderr; silent when stderr is not a terminal."""

    def __init__(self, label: str, stream=None, width: int = 30):
        self.stream = stream or sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.label, self.width, self._last = label, width, 0.0
        self._latest: tuple | None = None  # the newest step, drawn by close() if it was skipped

    def __call__(self, k: int, total: int, state, *, force: bool = False) -> None:
        if not self.enabled:
            return
        self._latest = (k, total, state)
        now = time.monotonic()
        if not force and k not in (0, total) and now - self._last < 0.1:
            return  # redraw at most ten times a second
        self._last = now
        frac = k / total if total else 1.0
        filled = int(round(frac * self.width))
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(f"\r{self.label} [{bar}] {k}/{total}  H_a {state.Ha:5.1f} %  H_r {state.Hr:5.1f} %")
        self.stream.flush()

    def close(self, note: str = "") -> None:
        if self.enabled:
            if self._latest is not None:
                self(*self._latest, force=True)  # the last step, even if it came within 0.1 s
            self.stream.write(f"  {note}\n" if note else "\n")
            self.stream.flush()


def run_scenario(scenario, *, steps: int | None = None, dt: float | None = None, on_step=None):
    """Simulate a validated scenario; returns common.coverage.simulate.SimulationResult.

    A scenario whose agents have bodies is simulated with them (Scenario.body_rule: the lab
    planner's rule keeps them apart after every step)."""
    from common.coverage.simulate import simulate

    region, agents, density = scenario.build()
    return simulate(scenario.scheme, region, agents, density,
                    dt=scenario.dt if dt is None else dt,
                    steps=scenario.steps if steps is None else steps,
                    tolerance=scenario.tolerance, on_step=on_step, bodies=scenario.body_rule())


def metrics_document(result, *, source: str = "", description: str = "") -> dict:
    """metrics.json: per-step and final H, H_r, H_a, and the final poses."""
    last = result.steps
    return {
        "scenario": source,
        "description": description,
        "scheme": result.scheme,
        "dt": result.dt,
        "steps": last,
        "converged": bool(result.converged),
        "per_step": {
            "step": list(range(last + 1)),
            "t": [float(t) for t in result.times],
            "H": [float(v) for v in result.H],
            "Hr": [float(v) for v in result.Hr],
            "Ha": [float(v) for v in result.Ha],
        },
        "initial": {"H": float(result.H[0]), "Hr": float(result.Hr[0]), "Ha": float(result.Ha[0])},
        # with bodies: the rule's clearance and how many steps it moved (docs/bodies.md)
        "bodies": None if result.bodies is None else {
            "clearance_m": float(result.bodies.clearance), "steps_limited": int(result.steps_limited_by_bodies)},
        "final": {
            "step": last,
            "t": float(result.times[-1]),
            "H": float(result.H[-1]),
            "Hr": float(result.Hr[-1]),
            "Ha": float(result.Ha[-1]),
            "poses": [
                {"id": agent.id, "position": [float(result.poses[-1, k, 0]), float(result.poses[-1, k, 1])],
                 "heading": float(result.poses[-1, k, 2])}
                for k, agent in enumerate(result.agents)
            ],
        },
    }


def write_run(result, out: Path, *, source: str, description: str, title: str, figure: bool = True) -> dict:
    """Write out/metrics.json (and out/figure.png); return the metrics document."""
    out.mkdir(parents=True, exist_ok=True)
    doc = metrics_document(result, source=source, description=description)
    (out / "metrics.json").write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    if figure:
        from services.figures import simulation_figure

        simulation_figure(out / "figure.png", result, title=title)
    return doc


def simulate_command(args) -> int:
    scenario = _load(args.scenario)
    from common.files.scenario import MAX_STEPS
    if args.steps is not None and not 0 <= args.steps <= MAX_STEPS:
        raise UsageError(f"--steps must be in 0..{MAX_STEPS}, got {args.steps}")
    if args.dt is not None and not (math.isfinite(args.dt) and 1e-6 <= args.dt <= 10.0):
        raise UsageError(f"--dt must be a number of seconds in 1e-6..10, got {args.dt}")
    out = _output_dir(args.out, "--out")
    bar = ProgressBar(Path(args.scenario).stem)
    result = None
    try:
        result = run_scenario(scenario, steps=args.steps, dt=args.dt, on_step=bar)
    finally:
        bar.close("converged: the laws vanished" if result is not None and result.converged else "")
    title = f"{Path(args.scenario).stem} ({scenario.scheme})"
    doc = write_run(result, out, source=str(args.scenario), description=scenario.description, title=title,
                    figure=not args.no_figure)
    f = doc["final"]
    print(f"{args.scenario}: {doc['steps']} steps of {doc['dt']} s"
          f"{' (converged)' if doc['converged'] else ''}: H_a {doc['initial']['Ha']:.1f} -> {f['Ha']:.1f} %, "
          f"H_r {doc['initial']['Hr']:.1f} -> {f['Hr']:.1f} %")
    if doc["bodies"] is not None:
        print(f"bodies kept apart ({doc['bodies']['clearance_m']} m + uncertainty, the lab planner's rule): "
              f"{doc['bodies']['steps_limited']} of {doc['steps']} steps moved by them")
    print(f"wrote {out / 'metrics.json'}" + ("" if args.no_figure else f" and {out / 'figure.png'}"))
    _write_run_mcap(result, scenario, out / "run.mcap", source=str(args.scenario))
    return 0


def _output_dir(path: str, option: str) -> Path:
    """Create the output directory before any long run, so a bad path fails at once."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{option} {out} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{option} {out}: cannot create the directory ({exc.strerror or exc})") from None
    return out


def _write_run_mcap(result, scenario, path: Path, *, source: str) -> None:
    """DIR/run.mcap: the run with the lab's models, for `covfleet analyze` / `covfleet compare` (issue 6)."""
    from services.coverage.simrun import write_simulation_mcap

    try:
        write_simulation_mcap(result, path, scenario=scenario, source=source)
    except ValueError as exc:  # the scenario's bounds should make this impossible: never exit 0 without it
        raise UsageError(f"{path} not written: {exc}") from None
    print(f"wrote {path} (covfleet analyze / compare)")


def _fmt(v: float | None, width: int = 7, digits: int = 1) -> str:
    if v is None:
        return f"{'-':>{width}}"
    text = f"{v:.{digits}f}"
    if digits > 1:  # the chapter's own precision: 98.95, 90.0
        text = text.rstrip("0")
        text = text + "0" if text.endswith(".") else text
    return f"{text:>{width}}"


def studies_command(args) -> int:
    folder = Path(args.scenarios) if args.scenarios else default_scenario_dir()
    if not folder.is_dir():
        raise UsageError(f"--scenarios {folder} is not a directory")
    if args.out:
        _output_dir(args.out, "--out")
    rows = []
    for name, filename, chapter_ha, chapter_hr in STUDIES:
        path = folder / filename
        if not path.exists():
            raise UsageError(f"study {name}: {path} is missing")
        scenario = _load(str(path))
        bar = ProgressBar(f"study {name}")
        started = time.perf_counter()
        result = None
        try:
            result = run_scenario(scenario, on_step=bar)
        finally:
            bar.close("converged" if result is not None and result.converged else "")
        elapsed = time.perf_counter() - started
        if args.out:
            write_run(result, Path(args.out) / path.stem, source=str(path), description=scenario.description,
                      title=f"Study {name}: {path.stem} ({scenario.scheme})")
        rows.append({
            "study": name, "scenario": filename, "scheme": scenario.scheme, "agents": len(scenario.agents),
            "steps": result.steps, "converged": bool(result.converged), "seconds": round(elapsed, 2),
            "initial_Ha": float(result.Ha[0]), "initial_Hr": float(result.Hr[0]),
            "Ha": float(result.Ha[-1]), "Hr": float(result.Hr[-1]),
            "chapter_Ha": chapter_ha, "chapter_Hr": chapter_hr,
        })
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"{'study':<6} {'scheme':<12} {'n':>2} {'steps':>6} {'H_a':>7} {'H_r':>7}   "
          f"{'chapter H_a':>11} {'chapter H_r':>11}   {'time (s)':>8}")
    for r in rows:
        print(f"{r['study']:<6} {r['scheme']:<12} {r['agents']:>2} {r['steps']:>6} {_fmt(r['Ha'])} {_fmt(r['Hr'])}   "
              f"{_fmt(r['chapter_Ha'], 11, 2)} {_fmt(r['chapter_Hr'], 11, 2)}   {r['seconds']:>8.1f}")
    by = {r["study"]: r for r in rows}
    if "III" in by and "IV" in by and by["III"]["Hr"] > 0:
        loss = 100.0 * (1.0 - by["IV"]["Hr"] / by["III"]["Hr"])
        print(f"study IV covers {loss:.1f} % less of the region than study III (chapter: 62.4 % less)")
    print("lab row: the chapter's H_a is the experiment's final value (98.95 %); it prints no H_r.")
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "studies.json").write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")
        print(f"wrote {args.out}/<study>/metrics.json, figure.png and {args.out}/studies.json")
    return 0
