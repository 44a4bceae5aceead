"""csp.py -> hasp.py -> plots.py for --game rps, and the stage layer every stage shares: run
directories, manifests, flags, devices, interrupts."""
import itertools
import json
import os
import time
from pathlib import Path

import numba
import numpy as np
import pytest
import torch

import csp
import generals_env
import hasp
import pipeline
import plots
import nets
import rps_env
from pipeline import GeneralsConfig, RPSConfig, Run

TINY = ["--n-subpolicies", "3", "--selfplay-seeds", "2", "--iterations", "3", "--n-envs", "16", "--no-progress"]


@pytest.fixture(autouse=True)
def restore_threads():
    threads, kernel_threads = torch.get_num_threads(), numba.get_num_threads()
    yield
    torch.set_num_threads(threads)
    numba.set_num_threads(kernel_threads)


def test_threads_bounds_torch_and_the_simulators_kernels(tmp_path):
    Run.open(GeneralsConfig, "generals", {"run_dir": str(tmp_path), "threads": 1})
    assert torch.get_num_threads() == 1 and numba.get_num_threads() == 1
    assert generals_env.set_threads(numba.config.NUMBA_NUM_THREADS + 3) == numba.config.NUMBA_NUM_THREADS
    with pytest.raises(ValueError, match="at least 1"):
        generals_env.set_threads(0)


def test_rps_pipeline_end_to_end(tmp_path):
    run = ["--game", "rps", "--run-dir", str(tmp_path)]
    assert csp.main([*run, *TINY]) == 0
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["members"] == {"sub_policies": ["csp_0.pt", "csp_1.pt", "csp_2.pt"],
                                   "selfplay": ["selfplay_0.pt", "selfplay_1.pt"]}
    for name in ("csp_1", "csp_2", "selfplay_0", "selfplay_1"):
        net, metadata = nets.load_checkpoint(tmp_path / f"{name}.pt")
        assert type(net).__name__ == "SymmetricPolicy" and metadata["iterations"] == 3
        assert metadata["config"]["n_subpolicies"] == 3
        assert len((tmp_path / "logs" / f"{name}.csv").read_text().splitlines()) == 4
    assert type(nets.load_checkpoint(tmp_path / "csp_0.pt")[0]).__name__ == "TablePolicy"

    stamp = (tmp_path / "csp_2.pt").stat().st_mtime_ns
    assert csp.main(run + ["--no-progress"]) == 0  # a rerun takes the run's flags from its manifest, keeps everything
    assert (tmp_path / "csp_2.pt").stat().st_mtime_ns == stamp

    assert hasp.main(run) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert set(results) == {"agents", "mixture", "payoff", "sub_policies"}
    assert set(results["agents"]) == {"HASP", "Random", "Self-Play seed 0", "Self-Play seed 1"}
    assert len(results["mixture"]) == 3 and np.isclose(sum(results["mixture"]), 1.0)
    payoff = np.asarray(results["payoff"])
    assert payoff.shape == (3, 3) and np.allclose(payoff, -payoff.T)
    for agent in results["agents"].values():
        table = rps_env.PolicyTable.from_json(agent["policy_table"])  # validates shapes and sums
        assert list(agent["winrate"]) == ["R", "P", "S", "repeat", "c", "c2", "c3", "c4"]
        assert agent["exploitability"] == pytest.approx(best_pure_reply(table))
    # HASP's exploitability is at most that of its best sub-policy mixture: no sub-policy beats it
    hasp_table = rps_env.PolicyTable.from_json(results["agents"]["HASP"]["policy_table"])
    for sub in results["sub_policies"]:
        assert rps_env.expected_reward(rps_env.PolicyTable.from_json(sub["policy_table"]), hasp_table) <= 1e-6

    assert plots.main(run) == 0
    text = (tmp_path / "tables.md").read_text()
    assert "Table 1" in text and "Table 2" in text and "HASP (ours)" in text and "HASP (paper)" in text
    for png in ("tsne.png", "payoff.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.rglob(".*.tmp"))
    stamps = {name: (tmp_path / name).stat().st_mtime_ns for name in ("tables.md", "tsne.png", "payoff.png")}
    assert plots.main(run) == 0   # "unchanged" means untouched: the same bytes are not written again
    assert {name: (tmp_path / name).stat().st_mtime_ns for name in stamps} == stamps


def test_hasp_uses_only_the_manifests_sub_policies(tmp_path):
    run = ["--game", "rps", "--run-dir", str(tmp_path)]
    assert csp.main([*run, *TINY]) == 0
    for stale in ("csp_3.pt", "csp_7.pt", "selfplay_5.pt"):  # another run's files in the same folder
        (tmp_path / stale).write_bytes((tmp_path / "csp_2.pt").read_bytes())
    assert hasp.main(run) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert len(results["mixture"]) == 3 and set(results["agents"]) == {"HASP", "Random", "Self-Play seed 0",
                                                                      "Self-Play seed 1"}


def test_quick_never_touches_the_default_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    committed = tmp_path / "runs" / "rps"
    committed.mkdir(parents=True)
    (committed / "csp_1.pt").write_bytes(b"the committed run")
    assert csp.main(["--game", "rps", "--quick", "--no-progress"]) == 0
    assert hasp.main(["--game", "rps", "--quick"]) == 0 and plots.main(["--game", "rps", "--quick"]) == 0
    assert [p.name for p in committed.iterdir()] == ["csp_1.pt"]
    assert (committed / "csp_1.pt").read_bytes() == b"the committed run"
    assert (tmp_path / "runs" / "quick" / "rps" / "tables.md").is_file()
    assert Run.open(GeneralsConfig, "generals", {"quick": True}).dir == Path("runs/quick/generals")


def test_flags_presets_and_validation_name_the_flag(tmp_path, capsys):
    quick = Run.open(GeneralsConfig, "generals", {"quick": True, "eval_games": 4, "run_dir": str(tmp_path)})
    assert quick.cfg.eval_games == 4 and quick.cfg.iterations == 2  # --quick never overrides a given flag
    for flags, message in ((["--quick", "--iterations", "0"], "--iterations must be >= 1, got 0"),
                           (["--scale", "-2"], "--scale must be > 0, got -2.0"),
                           (["--n-subpolicies", "2"], "--n-subpolicies must be >= 3"),
                           (["--probe-states", "3", "--tsne-points", "4"], "--probe-states (3) must be at least")):
        assert csp.main(["--game", "generals", "--run-dir", str(tmp_path / "x"), *flags]) == 1
        assert message in capsys.readouterr().err
    assert csp.main(["--game", "rps", "--n-subpolicies", "1", "--run-dir", str(tmp_path)]) == 1
    assert "--n-subpolicies must be >= 2, got 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        csp.main(["--game", "rps", "--iterations", "many"])
    with pytest.raises(SystemExit):
        csp.main(["--no-such-flag"])
    assert not (tmp_path / "x").exists()


def test_flags_work_with_or_without_game_and_help_lists_them(capsys):
    seen = {}
    stages = {game: (lambda run, game=game: seen.setdefault(game, run.cfg)) for game in ("rps", "generals")}
    assert pipeline.stage_main(["--eval-only", "--hasp-seeds", "2", "--run-dir", "/nonexistent/x"], stages, "d") == 0
    assert seen["generals"].eval_only and seen["generals"].hasp_seeds == 2 and seen["rps"].run_dir == "/nonexistent/x"
    assert pipeline.stage_main(["--help"], stages, "d", subcommands={"learn": "the learner"}) == 0
    out = capsys.readouterr().out   # without --game: one screen, the subcommands and where the flags are
    assert len(out.splitlines()) < 15 and "learn" in out and "--game generals --help" in out
    assert pipeline.stage_main(["--game", "generals", "--help"], stages, "d") == 0
    out = capsys.readouterr().out
    assert "--hasp-seeds INT" in out and "HASP training runs (default: 3)" in out and "--tsne-games" not in out
    with pytest.raises(SystemExit):
        pipeline.stage_main(["--game", "rps", "--eval-only"], stages, "d")  # a generals flag given to rps


def test_cli_errors_are_one_line_and_write_nothing(tmp_path, capsys):
    for main in (hasp.main, plots.main):   # they read a run: one that is not there is not made
        assert main(["--game", "rps", "--run-dir", str(tmp_path)]) == 1
        assert "not a run directory (no manifest.json); make the run first with python csp.py --game rps" in \
            capsys.readouterr().err
        assert not (tmp_path / "manifest.json").exists()
    (tmp_path / "manifest.json").write_text("{not json")
    assert hasp.main(["--game", "rps", "--run-dir", str(tmp_path)]) == 1
    assert "manifest.json is not valid JSON" in capsys.readouterr().err
    # an unavailable device is one line, before anything is written
    device_dir = tmp_path / "device"
    for device in ("foo", "cuda:7" if torch.cuda.is_available() else "cuda"):
        assert csp.main(["--game", "rps", "--device", device, "--run-dir", str(device_dir)]) == 1
        err = capsys.readouterr().err
        assert err.startswith("error: --device") and err.count("\n") == 1
    assert not device_dir.exists()


def test_a_rerun_names_the_run_first_and_says_each_group_of_stages_in_one_line(tmp_path, capsys):
    run = ["--game", "rps", "--quick", "--no-progress", "--run-dir", str(tmp_path)]
    assert csp.main(run) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"rps run in {tmp_path}: a new run"
    assert any(line.startswith("  csp_1: made csp_1.pt in ") for line in lines)  # a stage that trains says so
    assert csp.main(run) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"rps run in {tmp_path}: 4 stages recorded, each reused while up to date"
    assert lines[1] == "  sub-policies (csp_0: the scripted repeat): up to date (reused csp_0 .. csp_2, 3 stages)"
    assert "  self-play seeds: up to date (reused selfplay_0)" in lines
    assert len(lines) == 6 and lines[-1] == f"manifest.json unchanged in {tmp_path}"
    (tmp_path / "csp_2.pt").unlink()   # a stage that is built comes after the reused ones before it
    assert csp.main(run) == 0
    lines = capsys.readouterr().out.splitlines()
    reused = lines.index("  sub-policies (csp_0: the scripted repeat): up to date (reused csp_0 .. csp_1, 2 stages)")
    assert lines[reused + 1].startswith("  csp_2: made csp_2.pt in ")


def test_ctrl_c_is_one_line_and_a_rerun_resumes(tmp_path, capsys, monkeypatch):
    run = ["--game", "rps", "--run-dir", str(tmp_path), *TINY]
    real = csp.train_rps_policy

    def interrupted(cfg, seed, opponent, log_path, desc):
        if desc.startswith("csp_2"):
            raise KeyboardInterrupt
        return real(cfg, seed, opponent, log_path, desc)
    monkeypatch.setattr(csp, "train_rps_policy", interrupted)
    assert csp.main(run) == 130
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "interrupted" in err
    stamp = (tmp_path / "csp_1.pt").stat().st_mtime_ns
    (tmp_path / ".csp_2.pt.x1y2.tmp").write_bytes(b"a write that a SIGKILL cut short")
    os.utime(tmp_path / ".csp_2.pt.x1y2.tmp", (time.time() - 600, time.time() - 600))  # ten minutes ago
    monkeypatch.setattr(csp, "train_rps_policy", real)
    assert csp.main(run) == 0
    assert (tmp_path / "csp_1.pt").stat().st_mtime_ns == stamp and (tmp_path / "selfplay_1.pt").is_file()
    assert not list(tmp_path.rglob(".*.tmp"))
    assert "removed the temp files of an interrupted write" in capsys.readouterr().out


def test_a_run_of_another_game_is_refused(tmp_path, capsys):
    (tmp_path / "manifest.json").write_text(json.dumps({"game": "generals", "config": {}, "stages": {}, "members": {}}))
    assert csp.main(["--game", "rps", "--run-dir", str(tmp_path)]) == 1
    assert "holds a 'generals' run, not 'rps'" in capsys.readouterr().err
    assert os.listdir(tmp_path) == ["manifest.json"]
    assert isinstance(Run.open(RPSConfig, "rps", {"run_dir": str(tmp_path / "new")}).cfg, RPSConfig)


def test_a_smaller_measurement_stage_never_replaces_a_larger_one(tmp_path):
    run = Run.open(RPSConfig, "rps", {"run_dir": str(tmp_path)})
    builds = []

    def build(games):
        builds.append(games)
        return dict(files=[], games=games)
    for games in (10, 5, 10, 20):
        record = run.stage("measure", dict(games=games, seed=1), [], lambda: build(games), at_least="games")
    assert builds == [10, 20] and record["games"] == 20
    run.stage("measure", dict(games=5, seed=2), [], lambda: build(5), at_least="games")  # another seed: measured
    assert builds == [10, 20, 5]


def best_pure_reply(table: rps_env.PolicyTable) -> float:
    """Exploitability by brute force: the best expected reward over every pure two-turn reply (a
    first move x, then a second move for each of the opponent's first moves: 3 x 27 replies; the
    other histories are never reached), each scored by the exact expected_reward."""
    best = -1.0
    for x in range(3):
        for second in itertools.product(range(3), repeat=3):
            turn2 = np.full((3, 3, 3), 1 / 3)
            turn2[x] = np.eye(3)[list(second)]
            best = max(best, rps_env.expected_reward(rps_env.PolicyTable(np.eye(3)[x], turn2), table))
    return best

