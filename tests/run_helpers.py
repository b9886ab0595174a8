"""Recordings for the replay/analyze/recover tests: one real loopback-lab run per test session
(router, recorder, sim, tracker, bridges, planner as processes), shared by the three test files,
and a `covfleet simulate`-style run of the same experiment written as MCAP."""
from __future__ import annotations

from pathlib import Path

_cache: dict[str, Path] = {}

LAB_NAME = "h6rec"
LAB_SECONDS = 12.0


def lab_recording(tmp_path_factory) -> Path:
    """DIR/run.mcap (with DIR/lab.toml) of a 3-robot loopback-lab run of about LAB_SECONDS s."""
    if "lab" not in _cache:
        from services.lab.up import LoopbackLab

        out = tmp_path_factory.mktemp("labrun")
        # no figure.png: these tests read run.mcap; test_loopback_lab checks the figure
        with LoopbackLab(out, robots=3, lab_name=LAB_NAME, figure=False) as lab:
            # keep recording 3 s past convergence: the analysis tests need >= 50 planner steps, and
            # the lab now converges in 4-6 s (it ended 0.1 s x 41..53 steps in with settle=1.0)
            lab.run(LAB_SECONDS, settle=3.0)
        assert lab.summary is not None
        path = out / "run.mcap"
        assert path.exists(), "the loopback lab did not leave run.mcap"
        _cache["lab"] = path
    return _cache["lab"]


def sim_recording(tmp_path_factory) -> Path:
    """run.mcap of scenarios/lab_experiment.json simulated by the core (same region and starts)."""
    if "sim" not in _cache:
        from common.files.scenario import load_scenario
        from services.coverage.commands import run_scenario
        from services.coverage.simrun import write_simulation_mcap

        repo = Path(__file__).resolve().parents[1]
        result = run_scenario(load_scenario(str(repo / "scenarios" / "lab_experiment.json")))
        out = tmp_path_factory.mktemp("simrun")
        _cache["sim"] = write_simulation_mcap(result, out / "run.mcap", source="lab_experiment.json")
    return _cache["sim"]
