"""HASP for generals (hasp.py), evaluate.py's agents and CLI, and the generals figures (plots.py),
on the --quick artefacts."""
import json
import re
import shutil

import numpy as np
import pytest
import torch
import torch.nn as nn

import evaluate
import generals_env as ge
import hasp
import plots
import nets
import options
import pipeline
import ppo


class FixedLogits(nn.Module):
    """A stand-in sub-policy: pass (prefer_pass) or never pass; counts the rows it is run on."""

    def __init__(self, prefer_pass: bool):
        super().__init__()
        self.prefer_pass, self.rows_seen = prefer_pass, 0

    def forward(self, obs):
        self.rows_seen += len(obs)
        logits = torch.zeros(len(obs), obs.shape[2] * obs.shape[3] * 8 + 1)
        logits[:, -1] = 100.0 if self.prefer_pass else -100.0
        return logits, torch.zeros(len(obs))


def test_bank_runs_each_sub_policy_only_on_the_samples_that_chose_it():
    sub_policies = [FixedLogits(True), FixedLogits(False)]
    bank = nets.SubPolicyBank(sub_policies)
    env = ge.GeneralsEnv(16, seed=0)
    obs, info = env.reset()
    for _ in range(30):   # some armies to move
        obs, _, _, _, info = env.step(np.full((16, 2), env.pass_action))
    choice = np.arange(32) % 2
    actions = bank.act(obs.reshape(32, *obs.shape[2:]), info["action_mask"].reshape(32, -1), choice)
    assert (actions[choice == 0] == env.pass_action).all()
    assert (actions[choice == 1] != env.pass_action).all()
    assert info["action_mask"].reshape(32, -1)[np.arange(32), actions].all()
    assert sub_policies[0].rows_seen == 16 and sub_policies[1].rows_seen == 16


def test_hasp_env_has_the_engine_interface_over_sub_policy_choices():
    env = hasp.HASPEnv(ge.GeneralsEnv(4, seed=1), nets.SubPolicyBank([FixedLogits(True), FixedLogits(False)]))
    obs, info = env.reset(seed=1)
    assert obs.shape == (4, 2, ge.N_CHANNELS, 12, 12) and info["action_mask"].shape == (4, 2, 2)
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(np.zeros((4, 2), dtype=np.int64))
    owned_army = (env.env.army * (env.env.owner >= 0)).sum(axis=(1, 2))
    assert env.env.tick.tolist() == [3] * 4 and (owned_army == 2 * 2).all()  # both passed: only growth
    with pytest.raises(ValueError, match="sub-policy indices"):
        env.step(np.full((4, 2), 2))


@pytest.mark.parametrize("side", [6, 12])
def test_meta_policy_shapes(side):
    meta = nets.MetaPolicy(ge.N_CHANNELS, 5, channels=8)
    logits, value = meta(torch.zeros(3, ge.N_CHANNELS, side, side, dtype=torch.int16))
    assert logits.shape == (3, 5) and value.shape == (3,)


def test_random_ensemble_picks_uniformly():
    bank = nets.SubPolicyBank([FixedLogits(True), FixedLogits(False), FixedLogits(True)])
    env = ge.GeneralsEnv(64, seed=2)
    obs, info = env.reset()
    player = nets.HASPAgent(None, bank, 64, 0, seed=0)
    for _ in range(50):
        player.act(env, obs, info["action_mask"])
    share = player.choices / player.choices.sum()
    assert np.abs(share - 1 / 3).max() < 0.03


def test_hasp_evaluate_and_plots_on_quick_artefacts(quick_generals_run, tmp_path, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(quick_generals_run, run_dir)
    quick = ["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir)]
    assert hasp.main(quick) == 0
    meta, metadata = nets.load_checkpoint(run_dir / "hasp_0.pt", expected_class="MetaPolicy")
    assert meta.kwargs["n_options"] == 4 and metadata["iterations"] == 2
    assert metadata["sub_policies"] == [f"csp_{i}.pt" for i in range(4)]
    assert metadata["interval"] == 4 and metadata["config"]["hasp_opponent"] == "pool"   # ours: the benchmark's pick
    # Table 4's paper row: a pick every tick in self-play, at the lr and net size of the runs before the levers
    _, paper = nets.load_checkpoint(run_dir / "hasp_paper_0.pt", expected_class="MetaPolicy")
    assert paper["interval"] == 1 and paper["config"]["hasp_opponent"] == "self"
    assert paper["ppo_config"]["lr"] == 3e-4 and paper["samples"] == 2 * 8 * 16 * 2   # both seats learn
    results = json.loads((run_dir / "results.json").read_text())["hasp"]
    assert set(results["table4"]) == {"HASP", pipeline.PAPER_HASP, "Random-Ens", "Self-Play"}
    for method, rows in results["table4"].items():
        assert set(rows) == {"expand_left", "expand_right", "expand_more", "FloBot", "min"}
        assert 0 <= rows["FloBot"]["win_rate"] <= 1 and rows["FloBot"]["games"] == 8
    assert len(results["table5"]["expand_left"]) == 4 and abs(sum(results["table5"]["expand_left"]) - 1) < 1e-9
    assert (run_dir / "hasp_vs_flobot.gif").stat().st_size > 1000
    capsys.readouterr()
    assert hasp.main(quick) == 0   # a rerun names the run first, then says its HASP seeds in one line
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"generals run in {run_dir}: ")
    assert lines[1] == "  HASP seeds: up to date (reused hasp_0 .. hasp_paper_0, 2 stages)"
    # --eval-only reuses the checkpoints and the stored evaluations: the same tables.
    before = (run_dir / "hasp_0.pt").stat().st_mtime_ns
    assert hasp.main(quick + ["--eval-only"]) == 0
    assert (run_dir / "hasp_0.pt").stat().st_mtime_ns == before
    assert json.loads((run_dir / "results.json").read_text())["hasp"]["table4"] == results["table4"]
    # A smaller evaluation never replaces a larger one; a larger one does.
    assert hasp.main(quick + ["--eval-only", "--hasp-eval-games", "2"]) == 0
    assert json.loads((run_dir / "evaluations.json").read_text())["HASP seed 0 vs FloBot"]["games"] == 8
    assert hasp.main(quick + ["--eval-only", "--hasp-eval-games", "10"]) == 0
    assert json.loads((run_dir / "evaluations.json").read_text())["HASP seed 0 vs FloBot"]["games"] == 10
    # the budget curve, then the figures
    assert evaluate.main(["curve", "--run-dir", str(run_dir), "--games", "4", "--json"]) == 0
    curve = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [p["policy"] for p in curve] == ["bc"] + [f"selfplay_0_round{r}" for r in range(4)]
    assert curve[0]["samples"] == 0 and all(b["samples"] > a["samples"] for a, b in zip(curve, curve[1:]))
    # Checkpoints left out of the tree (an ablation arm's): the stored points still print, by the
    # digests the manifest recorded; a point that would need a new match names the missing file.
    aside = tmp_path / "aside"
    aside.mkdir()
    for name in ["bc.pt"] + [f"selfplay_0_round{r}.pt" for r in range(4)]:
        shutil.move(run_dir / name, aside / name)
    assert evaluate.main(["curve", "--run-dir", str(run_dir), "--games", "4", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == curve
    assert evaluate.main(["curve", "--run-dir", str(run_dir), "--games", "6"]) != 0
    assert "bc.pt does not exist" in capsys.readouterr().err
    for name in aside.iterdir():
        shutil.move(name, run_dir / name.name)
    assert plots.main(["--game", "generals", "--run-dir", str(run_dir)]) == 0
    tables = (run_dir / "tables.md").read_text()
    assert "Table 3" in tables and "Table 4" in tables and "Table 5" in tables and "paper: 77%" in tables
    assert "| HASP (paper) |" in tables and "| HASP (ours) |" in tables and f"| {pipeline.PAPER_HASP} (ours) |" in tables
    assert "| csp_1 | csp_2 | csp_3 |" in tables and "| its start (BC) vs the same opponent |" in tables
    assert "| expand_left |" in tables and "| selfplay_0_round3 |" in tables
    assert not re.search(r"-0\.0+( |$)", tables)  # no negative zero in any cell
    for name in ("tsne.png", "learning_curves.png", "flobot_budget.png"):
        assert (run_dir / name).stat().st_size > 1000


def test_references_rows_and_the_lp_route_on_quick_artefacts(quick_generals_run, tmp_path):
    """--references: each sub-policy alone, Random-Ens per game and the LP route, over the
    sub-policies and over them and the self-play seed; each mixture is the maximin answer to the
    payoff matrix its matches measured (2 * score - 1, antisymmetric)."""
    run_dir = tmp_path / "run"
    shutil.copytree(quick_generals_run, run_dir)
    assert hasp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir), "--references"]) == 0
    results = json.loads((run_dir / "results.json").read_text())["hasp"]
    subs = [f"csp_{i}" for i in range(4)]
    assert list(results["references"]) == [*subs, "Random-Ens per game", "HASP-Nash", "HASP-Nash with Self-Play"]
    evaluations = json.loads((run_dir / "evaluations.json").read_text())
    members = results["nash_selfplay"]["members"]
    assert members == [*subs, "selfplay_0"]
    payoff = np.asarray(results["nash_selfplay"]["payoff"])
    np.testing.assert_allclose(payoff, -payoff.T)
    np.testing.assert_allclose(payoff[:4, :4], results["sub_policy_payoff"])
    for i, j in [(0, 1), (2, 4), (3, 4)]:
        assert payoff[i, j] == pytest.approx(2 * evaluations[f"{members[i]} vs {members[j]}"]["score"] - 1)
    for stage, matrix in (("hasp_nash", payoff[:4, :4]), ("hasp_nash_selfplay", payoff)):
        mixture, metadata = nets.load_checkpoint(run_dir / f"{stage}.pt", expected_class="MixturePolicy")
        weights = np.asarray(mixture.kwargs["weights"])
        assert metadata["sub_policies"] == [f"{m}.pt" for m in members[:len(matrix)]]
        # the maximin property: no column holds the mixture below the game value, which is 0 here
        assert (weights @ matrix >= metadata["game_value"] - 1e-6).all() and abs(metadata["game_value"]) < 1e-6
    assert plots.main(["--game", "generals", "--run-dir", str(run_dir)]) == 0
    tables = (run_dir / "tables.md").read_text()
    assert "| HASP-Nash with Self-Play |" in tables and "score % of each self-play seed against csp_0-csp_3" in tables


def test_references_are_played_and_kept_while_self_play_still_trains(quick_generals_run, tmp_path, capsys):
    """Self-Play comes last: while another command still trains it, --references plays everything
    else, keeps it in evaluations.json, and names the missing stage."""
    run_dir = tmp_path / "run"
    shutil.copytree(quick_generals_run, run_dir)
    manifest = json.loads((run_dir / "manifest.json").read_text())
    del manifest["members"]["selfplay"]
    (run_dir / "manifest.json").write_text(json.dumps(manifest))
    before = set(json.loads((run_dir / "evaluations.json").read_text()))
    assert hasp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir), "--references"]) != 0
    assert "has no selfplay in its manifest" in capsys.readouterr().err
    after = set(json.loads((run_dir / "evaluations.json").read_text()))
    added = after - before   # csp.py has already played each generation against FloBot
    for agent in ("HASP seed 0", "csp_3", "Random-Ens per game", "HASP-Nash"):
        assert f"{agent} vs FloBot" in after and f"{agent} vs expand_left" in added
    assert not any("Self-Play" in name or "selfplay" in name for name in added)


def test_hasp_uses_exactly_the_manifests_sub_policies(quick_generals_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(quick_generals_run, run_dir)
    for stale in ("csp_4.pt", "csp_5.pt", "selfplay_1.pt"):  # files of another run, left in the folder
        shutil.copy(run_dir / "csp_3.pt", run_dir / stale)
    assert hasp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir)]) == 0
    _, metadata = nets.load_checkpoint(run_dir / "hasp_0.pt")
    assert metadata["sub_policies"] == [f"csp_{i}.pt" for i in range(4)]
    evaluations = json.loads((run_dir / "evaluations.json").read_text())
    assert not any("seed 1" in name for name in evaluations)
    # a HASP checkpoint refuses to play over a sub-policy that changed after it was trained
    shutil.copy(run_dir / "csp_0.pt", run_dir / "csp_1.pt")
    with pytest.raises(nets.CheckpointError, match="csp_1.pt changed after HASP was trained"):
        evaluate.agent_factory(str(run_dir / "hasp_0.pt"))


def test_missing_artefacts_give_a_clear_error(tmp_path, capsys):
    assert hasp.main(["--game", "generals", "--run-dir", str(tmp_path)]) == 1
    assert "not a run directory (no manifest.json); make the run first with python csp.py" in capsys.readouterr().err
    for main in (hasp.main, plots.main):   # a wrong --run-dir is named, and no folder is made
        assert main(["--game", "generals", "--run-dir", str(tmp_path / "nowhere")]) == 1
        assert "--run-dir" in capsys.readouterr().err and not (tmp_path / "nowhere").exists()
    assert evaluate.main(["curve", "--run-dir", str(tmp_path / "nowhere")]) == 1
    assert "no such run directory" in capsys.readouterr().err and not (tmp_path / "nowhere").exists()


def test_the_sub_policies_ppo_flags_are_refused_by_hasp_not_silently_ignored(capsys):
    """hasp.py's high-level policy trains with its own --hasp-* PPO settings: a flag of the
    sub-policies' PPO (csp.py's) given to it is refused, naming it, before any run is opened."""
    for flags in (["--n-minibatches", "8"], ["--gae-lambda=0.9"], ["--clip-coef", "0.1"], ["--no-anneal-lr"]):
        assert hasp.main(["--game", "generals", "--run-dir", "nowhere", *flags]) == 1
        err = capsys.readouterr().err
        assert flags[0].split("=")[0] in err and "--hasp-update-epochs" in err
    assert {"n_minibatches", "gae_lambda", "clip_coef", "lr", "update_epochs"} <= set(hasp.NOT_HASP_PPO)
    assert "n_steps" not in hasp.NOT_HASP_PPO   # the high-level policy's rollout length: it reads that one
    with pytest.raises(SystemExit) as help_exit:   # the benchmark's own --lr (its learning rate) is not refused
        hasp.main(["bench", "--lr", "0.01", "--help"])
    assert help_exit.value.code == 0 and "--lr" in capsys.readouterr().out


def test_every_ppo_flag_of_hasp_reaches_the_high_level_policys_ppo():
    """hasp_ppo_config builds the high-level policy's PPOConfig from the flags tagged hasp_ppo=: each
    one shown for it arrives, from a run's config and from the benchmark's (whose --lr it is)."""
    given = dict(hasp_lr=0.05, hasp_update_epochs=3, hasp_ent_coef=0.2, hasp_ent_anneal=True, n_steps=5,
                 gamma=0.9, hasp_interval=2, precision="bf16", compile="on")
    bench = {("lr" if k == "hasp_lr" else k): v for k, v in given.items()}
    for cfg in (pipeline.GeneralsConfig(**given), pipeline.HASPBenchConfig(**bench)):
        ppo_cfg = hasp.hasp_ppo_config(cfg, seed=11, iterations=7)
        assert (ppo_cfg.lr, ppo_cfg.update_epochs, ppo_cfg.ent_coef, ppo_cfg.anneal_ent, ppo_cfg.n_steps) == (
            0.05, 3, 0.2, True, 5)
        assert ppo_cfg.gamma == pytest.approx(0.81) and (ppo_cfg.seed, ppo_cfg.iterations) == (11, 7)
        assert ppo_cfg.precision == "bf16" and ppo_cfg.compile is True
        # the sub-policies' settings do not leak in: PPOConfig's defaults, which NOT_HASP_PPO refuses as flags
        assert ppo_cfg.n_minibatches == ppo.PPOConfig().n_minibatches


def test_the_papers_hasp_preset_keeps_the_key_its_runs_were_made_with():
    """PAPER_HASP_SETTINGS states the paper's settings; they are the values the high-level policy's
    settings had before each lever was added, so the committed hasp_paper_<k> stages stay current."""
    hasp_fields = options.key_fields(pipeline.GeneralsConfig, "hasp")
    before = {k: v for k, v in options.later_values(pipeline.GeneralsConfig).items() if k in hasp_fields}
    assert pipeline.PAPER_HASP_SETTINGS == before
    cfg = pipeline.paper_config(pipeline.GeneralsConfig(hasp_interval=16, hasp_opponent="pool", hasp_lr=1e-2))
    assert (cfg.hasp_interval, cfg.hasp_opponent, cfg.hasp_lr) == (1, "self", 3e-4)
