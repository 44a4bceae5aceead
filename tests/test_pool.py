"""The pool's diversity (evaluate.pool_diversity, python hasp.py pool) and the ways csp.py makes a pool
(--csp-styles, --csp-margin, --csp-opponent, --bc-from), against known answers and on --quick artefacts."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import csp
import evaluate
import generals_env as ge
import hasp
import pipeline
import plots
import rewards

ROCK_PAPER_SCISSORS = np.array([[0.5, 0.0, 1.0], [1.0, 0.5, 0.0], [0.0, 1.0, 0.5]])   # rock, paper, scissors


def test_a_pool_of_rock_paper_and_scissors_players_is_as_diverse_as_a_pool_can_be():
    pool = evaluate.pool_diversity(ROCK_PAPER_SCISSORS, ["rock", "paper", "scissors"])
    assert pool["dominant"] == [] and pool["nash_support"] == ["rock", "paper", "scissors"]
    np.testing.assert_allclose(pool["nash"], [1 / 3] * 3, atol=1e-9)
    # p^T [A]+ p with A = 2 score - 1: three entries of +1, each weighted 1/9
    assert pool["effective_diversity"] == pytest.approx(1 / 3)
    # a selector told its opponent wins every game; the best single member loses one matchup outright
    assert pool["gain"] == pytest.approx(100.0) and pool["gain_mean"] == pytest.approx(50.0)
    assert pool["cycles"] == [["rock", "scissors", "paper"]]   # rock beats scissors beats paper beats rock
    assert all(pool["criteria"].values())


def test_a_pool_with_a_dominant_member_gains_nothing_from_a_selector():
    score = np.array([[0.5, 0.7, 0.8, 0.6], [0.3, 0.5, 0.9, 0.4], [0.2, 0.1, 0.5, 0.6], [0.4, 0.6, 0.4, 0.5]])
    pool = evaluate.pool_diversity(score, ["a", "b", "c", "d"])
    assert pool["dominant"] == ["a"] and pool["nash_support"] == ["a"]
    assert pool["effective_diversity"] == pytest.approx(0.0) and pool["gain"] == pytest.approx(0.0)
    # on average over opponents a per-opponent pick still does better (b crushes c): not the criterion
    assert pool["gain_mean"] == pytest.approx(100 * (np.mean([0.5, 0.7, 0.9, 0.6]) - np.mean(score[0])))
    assert pool["cycles"] == [["b", "c", "d"]]   # a cycle among the dominated members: b > c > d > b
    assert pool["criteria"] == dict(no_dominant=False, nash_spread=False, gain=False, cycle=True)


def test_cycles_need_every_edge_at_the_threshold_and_bad_matrices_are_refused():
    weak = 0.5 + (ROCK_PAPER_SCISSORS - 0.5) * 0.09   # every edge 54.5%: a cycle, but not one that counts
    assert evaluate.pool_diversity(weak, ["r", "p", "s"])["cycles"] == []
    with pytest.raises(ValueError, match="score \\+ score.T = 1"):
        evaluate.pool_diversity(np.full((3, 3), 0.6), ["r", "p", "s"])
    with pytest.raises(ValueError, match="must be \\(2, 2\\)"):
        evaluate.pool_diversity(ROCK_PAPER_SCISSORS, ["r", "p"])


def test_style_stats_of_players_that_never_move_are_their_generals():
    games, seed = 6, 3
    stats = evaluate.style_stats("idle", games, seed, max_ticks=20)
    env = evaluate.maps(games, seed, 0, 20)
    env.reset()
    rows, cols = np.nonzero(env.kind == ge.GENERAL)[1:]
    assert stats["land"]["left"] == pytest.approx(np.mean(cols < env.width // 2))
    assert stats["land"]["top"] == pytest.approx(np.mean(rows < env.height // 2))
    assert stats["land"]["left"] + stats["land"]["right"] == pytest.approx(1.0)
    assert stats["cities"] == 0.0 and stats["contact_share"] == 0.0 and np.isnan(stats["first_contact"])
    moving = evaluate.style_stats("flobot", 4, seed, max_ticks=200)
    assert moving["contact_share"] > 0 and 0 < moving["first_contact"] < 200


def test_the_anneal_ends_after_the_first_third():
    cfg = pipeline.GeneralsConfig(achievement_coef=0.3)
    assert [csp.style_coef(cfg, done, 30) for done in (0, 5, 10, 29)] == pytest.approx([0.3, 0.15, 0.0, 0.0])
    with pytest.raises(ValueError, match="--csp-styles takes"):
        pipeline.validate(pipeline.GeneralsConfig(csp_styles="rush,middle"))
    assert set(rewards.STYLES) >= {"rush", "cities", "defence", "top", "bottom", "left", "right"}


def test_pool_pilot_flags_on_quick_artefacts(quick_generals_run, tmp_path, monkeypatch, capsys):
    """--bc-from borrows the clone and its record; --csp-styles gives each generation its annealed
    style; --csp-opponent first trains every generation against csp_0; --csp-margin stops a
    generation at the first milestone where it scores enough; hasp.py pool measures the pool and
    plots.py tabulates it, with the members' styles beside the clone's."""
    run_dir = tmp_path / "pilot"
    scores = iter([0.2, 0.9, 0.9])   # one milestone each: csp_1 runs to the cap, csp_2 and csp_3 stop
    monkeypatch.setattr(csp, "milestone_score", lambda run, net, name, against: next(scores))
    flags = ["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir), "--bc-from",
             str(quick_generals_run), "--only", "csp", "--n-subpolicies", "3", "--csp-styles", "rush,cities",
             "--csp-opponent", "first", "--csp-margin", "0.6", "--milestone-iterations", "1"]
    assert csp.main(flags) == 0
    assert (run_dir / "bc.pt").read_bytes() == (quick_generals_run / "bc.pt").read_bytes()
    manifest = json.loads((run_dir / "manifest.json").read_text())
    source = json.loads((quick_generals_run / "manifest.json").read_text())["stages"]["bc"]
    assert manifest["stages"]["bc"]["metrics"] == source["metrics"]   # the clone's record travels with it
    stages = manifest["stages"]
    assert [m["score"] for m in stages["csp_1"]["milestones"]] == [0.2] and not stages["csp_1"]["stopped_early"]
    assert [m["score"] for m in stages["csp_2"]["milestones"]] == [0.9] and stages["csp_2"]["stopped_early"]
    assert stages["csp_2"]["samples"] < stages["csp_1"]["samples"]
    chain = json.loads((run_dir / "results.json").read_text())["csp"]["chain"]
    assert [g["style"] for g in chain] == ["rush", "cities", "rush"]   # the styles in turn
    assert {"csp_1 vs csp_0", "csp_2 vs csp_0"} <= set(json.loads((run_dir / "evaluations.json").read_text()))
    log = (run_dir / "logs/csp_1.csv").read_text().splitlines()
    assert log[0].endswith("achievement_coef") and float(log[1].split(",")[-1]) == pytest.approx(0.1)

    outside = tmp_path / "outside.pt"
    shutil.copy(quick_generals_run / "csp_3.pt", outside)
    capsys.readouterr()
    assert hasp.main(["pool", "--run-dir", str(run_dir), "--games", "2", "--style-games", "2", "--threads", "1"]) == 0
    assert hasp.main(["pool", "csp_0.pt", str(outside), "--run-dir", str(run_dir), "--games", "2",
                      "--style-games", "0", "--name", "with_outside"]) == 0
    assert "criteria: no_dominant" in capsys.readouterr().out
    pools = json.loads((run_dir / "results.json").read_text())["pool"]
    assert pools["sub_policies"]["members"] == ["csp_0", "csp_1", "csp_2", "csp_3"]
    assert set(pools["sub_policies"]["style"]) == {"bc", "csp_0", "csp_1", "csp_2", "csp_3"}
    assert pools["with_outside"]["files"] == ["csp_0.pt", "../outside.pt"]   # no folder of this machine
    same_stem = tmp_path / "elsewhere" / "csp_1.pt"   # csp_1.pt of two runs: each named by its folder too
    same_stem.parent.mkdir()
    shutil.copy(quick_generals_run / "csp_3.pt", same_stem)
    assert hasp.main(["pool", "csp_1.pt", str(same_stem), "--run-dir", str(run_dir), "--games", "2",
                      "--style-games", "2", "--name", "two_csp_1"]) == 0
    pools = json.loads((run_dir / "results.json").read_text())["pool"]
    assert pools["two_csp_1"]["members"] == ["pilot/csp_1", "elsewhere/csp_1"]
    assert set(pools["two_csp_1"]["style"]) == {"bc", "pilot/csp_1", "elsewhere/csp_1"}
    assert hasp.member_labels(Path("runs/r"), ["csp_1.pt", "../b/csp_1.pt", "../c/csp_2.pt"]) == [
        "r/csp_1", "b/csp_1", "csp_2"]
    assert plots.main(["--game", "generals", "--run-dir", str(run_dir)]) == 0
    assert plots.main(["pools", str(tmp_path)]) == 0 and (tmp_path / "curves.png").stat().st_size > 10_000
    assert plots.main(["pools", str(run_dir / "logs")]) == 1   # a folder that holds no pilot
    assert "no pilot folder" in capsys.readouterr().err
    tables = (run_dir / "tables.md").read_text()
    assert "### Pool `sub_policies`" in tables and "### Pool `with_outside`" in tables
    assert "| style (annealed bonus) | rush | cities | rush |" in tables and "| effective diversity" in tables
    for argv, message in ((["pool", "csp_0.pt", "--run-dir", str(run_dir)], "at least two different members"),
                          (["pool", "nothing.pt", "csp_0.pt", "--run-dir", str(run_dir)], "no checkpoint nothing.pt")):
        assert hasp.main(argv) == 1
        assert message in capsys.readouterr().err
    other = tmp_path / "other"
    assert csp.main(flags[:5] + [str(other), "--bc-from", str(quick_generals_run), "--until", "bc", "--bc-lr",
                                 "0.5"]) == 1
    assert "made with other warm-start flags" in capsys.readouterr().err
