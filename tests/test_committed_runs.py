"""Every committed run's tables are what plots.py makes from its committed results: regenerated
from a copy (checkpoints left out: plots.py reads only results, manifests and logs), byte for byte."""
import json
import shutil
from pathlib import Path

import pytest

import plots

ROOT = Path(__file__).resolve().parents[1]
RUN_DIRS = sorted(p.parent for p in (ROOT / "runs").glob("**/tables.md"))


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
