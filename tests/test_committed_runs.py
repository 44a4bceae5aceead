"""Every committed run's tables are what plots.py makes from its committed results: regenerated
from a copy (checkpoints left out: plots.py reads only results, manifests and logs), byte for byte.
And every committed generals run's stage keys are what pipeline.GENERALS_STAGES gives its config
today, so that no run goes stale when the config changes."""
import dataclasses
import json
import shutil
from pathlib import Path

import pytest

import pipeline
import plots
import options

ROOT = Path(__file__).resolve().parents[1]
RUN_DIRS = sorted(p.parent for p in (ROOT / "runs").glob("**/tables.md"))
GENERALS_RUNS = sorted(p.parent for p in (ROOT / "runs").glob("**/manifest.json")
                       if json.loads(p.read_text()).get("game") == "generals")


def plots_args(run_dir: Path) -> list[str]:
    manifest = run_dir / "manifest.json"
    if manifest.is_file():
        return ["--game", json.loads(manifest.read_text())["game"], "--run-dir", str(run_dir)]
    return ["ablation", str(run_dir)]


@pytest.mark.slow
@pytest.mark.parametrize("run_dir", RUN_DIRS, ids=[str(p.relative_to(ROOT)) for p in RUN_DIRS])
def test_committed_tables_are_what_plots_makes_of_the_committed_results(run_dir, tmp_path, monkeypatch):
    copy = tmp_path / run_dir.relative_to(ROOT)
    shutil.copytree(ROOT / "runs", tmp_path / "runs", ignore=shutil.ignore_patterns("*.pt", "*.gif", "*.png"))
    monkeypatch.chdir(tmp_path)   # runs name each other relative to the repository root
    assert plots.main(plots_args(copy.relative_to(tmp_path))) == 0
    assert (copy / "tables.md").read_text() == (run_dir / "tables.md").read_text()


@pytest.mark.parametrize("run_dir", GENERALS_RUNS, ids=[str(p.relative_to(ROOT)) for p in GENERALS_RUNS])
def test_committed_generals_runs_keep_their_stage_keys(run_dir, monkeypatch):
    monkeypatch.chdir(ROOT)
    run = pipeline.Run.open(pipeline.GeneralsConfig, "generals", {"run_dir": str(run_dir.relative_to(ROOT))},
                            existing=True)
    checked, borrowed = 0, 0
    for stage, record in run.manifest["stages"].items():
        expected = pipeline.generals_stage_key(run.cfg, stage)   # the key csp.py and hasp.py give it today
        copied = {"seed_policy", "heldout_from", "bc_from"} & set(record["key"])  # csp_0, the held-out agents, bc: another run's
        borrowed += bool(copied)
        if expected is not None and not copied:
            assert record["key"] == expected, stage
            checked += 1
    assert checked or borrowed   # a pilot whose first trained stage is still unfinished holds only borrowed ones


def test_the_default_generals_run_is_what_the_defaults_make(monkeypatch):
    """`python csp.py && python hasp.py` on a fresh clone reuse the committed runs/generals: its
    manifest holds exactly the flags' defaults (a field it lacks is at the value runs had before
    it) but the parts it borrows from the 1M run, which it states, so that the same commands with
    those two flags in an empty directory would make the same run."""
    monkeypatch.chdir(ROOT)
    cls = pipeline.GeneralsConfig
    recorded = json.loads((ROOT / "runs/generals/manifest.json").read_text())["config"]
    defaults = {k: v for k, v in dataclasses.asdict(cls()).items() if k not in options.runtime_fields(cls)}
    effective = {**options.later_values(cls), **recorded}
    borrowed = dict(seed_policy="runs/generals_1m_value/csp_0.pt", heldout_from="runs/generals_1m_value")
    assert {k: effective.get(k) for k in defaults} == {**defaults, **borrowed}


def test_no_stage_config_default_points_into_a_run():
    """A new run directory trains everything from scratch: no default of a stage's config names a
    file or folder under runs/ (but --run-dir, where the run goes)."""
    import learner
    for cls in (pipeline.GeneralsConfig, pipeline.RPSConfig, pipeline.HASPBenchConfig, learner.LearnerConfig):
        pointing = {f.name: f.default for f in dataclasses.fields(cls)
                    if isinstance(f.default, str) and "runs/" in f.default and f.name != "run_dir"}
        assert pointing == {}, cls.__name__
