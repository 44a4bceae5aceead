"""The learner on known answers: advantages and returns on a hand-built trajectory (bootstrapping at
autoreset, at the tick cap and at the rollout's end), PPO from scratch learning small generals games
within a stated budget (CleanRL-style smoke runs), and the learner benchmark's command."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn as nn

import learner
import flobot
import generals_env
import nets
import pipeline
import ppo
import rewards

pytestmark = pytest.mark.usefixtures("one_thread")  # tiny nets: threads only add contention




class ScriptedGames:
    """One env, two seats. Games run on a fixed script: the first ends by a capture at its 3rd step
    (seat 0 wins, reward +1/-1), the second is cut by the tick cap at its 2nd step (a draw, 0), the
    third is still running when the rollout ends. Every other step pays seat 0 a reward of 0.1."""
    n_envs, n_players = 1, 2
    ENDS = {2: "terminated", 4: "truncated"}  # step index -> how the game ends there

    def __init__(self):
        self.t = 0

    def observation(self):
        return np.zeros((1, 2, 3), dtype=np.float32), {"action_mask": np.ones((1, 2, 2), dtype=bool),
                                                       "winner": np.array([-1])}

    def reset(self, seed=None):
        self.t = 0
        return self.observation()

    def step(self, actions):
        end = self.ENDS.get(self.t)
        reward = np.array([[1.0, -1.0]] if end == "terminated" else [[0.1, 0.0]], dtype=np.float32)
        self.t += 1
        obs, info = self.observation()
        info["winner"] = np.array([0 if end == "terminated" else -1])
        return obs, reward, np.array([end == "terminated"]), np.array([end == "truncated"]), info


class ConstantCritic(nn.Module):
    """Uniform policy over 2 actions, value 0.5 everywhere."""

    def __init__(self):
        super().__init__()
        self.unused = nn.Linear(1, 1)

    def forward(self, obs):
        return torch.zeros(len(obs), 2), torch.full((len(obs),), 0.5)


def test_advantages_and_returns_on_a_hand_built_trajectory():
    env, net, gamma = ScriptedGames(), ConstantCritic(), 0.5
    cfg = ppo.PPOConfig(n_steps=7, gamma=gamma, gae_lambda=1.0)
    obs, info = env.reset()
    buf = ppo.Rollout.empty(7, 1, torch.as_tensor(obs[:, [0]]), 2, with_reference=False)
    carry = ppo.Carry(obs=obs, info=info, memory=None, ref_memory=None, starts=torch.ones(1, dtype=torch.bool),
                      game_return=np.zeros((1, 1)))
    scores, returns = ppo.collect_rollout(env, net, cfg, [0], [ScriptedSeat1()], None, None, carry, buf)
    assert buf.ended[:, 0].tolist() == [0, 0, 1, 0, 1, 0, 0]
    assert buf.starts[:, 0].tolist() == [True, False, False, True, False, True, False]
    np.testing.assert_allclose(scores[:, 0], [1.0, 0.5])            # a win, then a draw at the tick cap
    np.testing.assert_allclose(returns[:, 0], [1.2, 0.2], rtol=1e-6)  # the env's own rewards summed per game
    advantages, rets = ppo.rollout_advantages(net, cfg, [0], carry, buf)
    # lambda = 1: returns are discounted sums within each game; the capture and the tick cap
    # bootstrap nothing, the unfinished game bootstraps the critic's 0.5 after the last step
    expected = [0.1 + 0.5 * 0.1 + 0.25 * 1.0, 0.1 + 0.5 * 1.0, 1.0,   # game 1: ends by a capture
                0.1 + 0.5 * 0.1, 0.1,                                  # game 2: cut by the tick cap
                0.1 + 0.5 * 0.1 + 0.25 * 0.5, 0.1 + 0.5 * 0.5]         # game 3: bootstrapped
    np.testing.assert_allclose(rets[:, 0].numpy(), expected, rtol=1e-6)
    np.testing.assert_allclose(advantages[:, 0].numpy(), np.array(expected) - 0.5, rtol=1e-6)
    # lambda = 0: one-step targets r + gamma V(s'), with V(s') = 0 where the game ended
    cfg0 = ppo.PPOConfig(n_steps=7, gamma=gamma, gae_lambda=0.0)
    _, one_step = ppo.rollout_advantages(net, cfg0, [0], carry, buf)
    np.testing.assert_allclose(one_step[:, 0].numpy(), [0.35, 0.35, 1.0, 0.35, 0.1, 0.35, 0.35], rtol=1e-6)


class ScriptedSeat1(ppo.Agent):
    def __init__(self):
        super().__init__(1, 1)

    def act(self, env, obs, action_mask, active=None):
        return np.zeros((1, 1), dtype=np.int64)


def test_return_scale_divides_by_the_running_std_of_the_discounted_return_and_resumes():
    """ReturnScale against a plain loop: R_t = gamma R_{t-1} + r_t per (game, seat), restarted after a
    game ends; every reward divided by sqrt of the population variance of all R so far (this step's
    included). A second scaler loaded from the first's state goes on with the same statistics."""
    rng = np.random.default_rng(0)
    gamma, steps, n_envs = 0.9, 12, 3
    rewards = rng.normal(0.0, 2.0, (steps, n_envs, 2))
    ended = rng.random((steps, n_envs)) < 0.25
    scale = ppo.ReturnScale(None, gamma)
    running, seen = np.zeros((n_envs, 2)), []
    for t in range(steps):
        running = gamma * running + rewards[t]
        seen.extend(running.ravel())
        expected = rewards[t] / np.sqrt(np.var(seen) + 1e-8)
        got = scale(None, rewards[t], ended[t], np.zeros(n_envs, dtype=bool), {})
        assert got.dtype == np.float32 and np.allclose(got, expected, rtol=1e-5)
        running[ended[t]] = 0.0
    assert scale.count == len(seen) and np.isclose(scale.mean, np.mean(seen)) and np.isclose(scale.var, np.var(seen))
    resumed = ppo.ReturnScale(None, gamma)
    resumed.load_state_dict(scale.state_dict())
    more = rng.normal(0.0, 2.0, (n_envs, 2))   # a resumed run's games start afresh
    assert np.allclose(resumed(None, more, ended[0], ended[0], {}),
                       more / np.sqrt(np.var(seen + list(more.ravel())) + 1e-8), rtol=1e-5)
    doubled = ppo.ReturnScale(lambda env, r, term, trunc, info: 2 * r, gamma)   # wraps another reward_fn
    assert np.allclose(doubled(None, rewards[0], ended[0], ended[0], {}),
                       2 * rewards[0] / np.sqrt(np.var(2 * rewards[0]) + 1e-8), rtol=1e-5)


class HeadStart(generals_env.GeneralsEnv):
    """Open 5x5 boards with a known answer: seat 0's general starts on the top row with 20 armies,
    seat 1's on the bottom row with 1, in the fog. Marching the stack down wins within a few ticks
    (the enemy general grows by 1 every 2 ticks); random moves scatter it and mostly draw at the cap."""
    HEAD_START = 20

    def _draw_maps(self, count):
        kind = np.full((count, self.n_tiles), generals_env.PLAIN, dtype=np.int8)
        owner = np.full((count, self.n_tiles), generals_env.NEUTRAL, dtype=np.int8)
        army = np.zeros((count, self.n_tiles), dtype=np.int32)
        games = np.arange(count)
        mine = self.rng.integers(0, self.width, count)
        theirs = (self.height - 1) * self.width + self.rng.integers(0, self.width, count)
        kind[games, mine] = kind[games, theirs] = generals_env.GENERAL
        owner[games, mine], owner[games, theirs] = 0, 1
        army[games, mine], army[games, theirs] = self.HEAD_START, 1
        return kind, owner, army


def test_compiled_training_is_the_same_training():
    """PPOConfig(compile=True) is a fast path of the same PPO: two iterations from the same seed
    give the same games and weights within float32 rounding of the eager passes'."""
    def train(compile: bool):
        torch.manual_seed(0)
        env = HeadStart(4, height=5, width=5, max_ticks=20, seed=0)
        net = nets.ConvPolicy(env.n_channels, channels=8, n_shared=1, n_head=1)
        cfg = ppo.PPOConfig(seed=0, iterations=2, n_steps=8, update_epochs=1, n_minibatches=2, compile=compile)
        history = ppo.train(env, net, cfg, opponents=[flobot.RandomAgent(4, 1, seed=0)], progress=False)
        return net, history
    (eager, eager_history), (compiled, compiled_history) = train(False), train(True)
    games = lambda history: [(r["games"], np.nan_to_num(r["win_rate"])) for r in history]  # noqa: E731
    assert games(eager_history) == games(compiled_history)
    assert eager.state_dict().keys() == compiled.state_dict().keys()   # checkpoints see the plain network
    for name, weight in eager.state_dict().items():
        assert torch.allclose(weight, compiled.state_dict()[name], atol=1e-5), name
    assert any((w != nets.ConvPolicy(compiled.kwargs["in_channels"], channels=8, n_shared=1, n_head=1).state_dict()[n])
               .any() for n, w in compiled.state_dict().items())   # and it did learn


def test_compile_auto_follows_the_machine_and_on_without_a_compiler_is_refused(monkeypatch, tmp_path):
    import shutil
    assert nets.resolve_compile("off", "cpu") is False
    monkeypatch.setattr(shutil, "which", lambda name: None)   # a machine without a C++ compiler
    assert nets.resolve_compile("auto", "cpu") is False
    with pytest.raises(ValueError, match="C\\+\\+ compiler"):
        nets.resolve_compile("on", "cpu")
    with pytest.raises(ValueError, match="--compile must be one of"):
        nets.resolve_compile("yes", "cpu")
    monkeypatch.setattr(shutil, "which", lambda name: "/usr/bin/" + name)
    assert nets.resolve_compile("auto", "cpu") is True
    quick = pipeline.Run.open(pipeline.GeneralsConfig, "generals", dict(quick=True, run_dir=str(tmp_path / "q")))
    assert quick.cfg.compile == "off"   # --quick's stages are too short to repay compiling
    full = pipeline.Run.open(pipeline.GeneralsConfig, "generals", dict(run_dir=str(tmp_path / "f")))
    assert full.cfg.compile == "on"


@pytest.mark.slow
@pytest.mark.parametrize("opponent", ["idle", "random"])
def test_ppo_from_scratch_learns_to_win_a_small_generals_game(opponent):
    """CleanRL-style smoke run with a stated answer: a random ConvPolicy starts near a draw (score
    <= 0.6 over its first 10 iterations) and, within 51,200 samples (100 iterations of 32 games x 16
    ticks), scores >= 0.9 over its last 10 iterations, i.e. wins at least 80% of its games, against
    the idle agent and against the random mover (the paper's reward, no shaping)."""
    torch.manual_seed(0)
    env = HeadStart(32, height=5, width=5, max_ticks=40, seed=0)
    net = nets.ConvPolicy(env.n_channels, channels=8, n_shared=2, n_head=1)
    other = flobot.IdleAgent(32, 1) if opponent == "idle" else flobot.RandomAgent(32, 1, seed=0)
    cfg = ppo.PPOConfig(seed=0, iterations=100, n_steps=16, lr=2e-3, anneal_lr=False, update_epochs=2,
                        ent_coef=0.01, gamma=0.99)
    history = ppo.train(env, net, cfg, opponents=[other], reward_fn=rewards.GeneralsReward(0.01), progress=False)

    def score(rows):
        games = np.array([r["games"] for r in rows])
        return float(np.nansum(np.nan_to_num([r["win_rate"] for r in rows]) * games) / games.sum())
    assert history[-1]["samples"] == 51_200
    assert score(history[:10]) <= 0.6
    assert score(history[-10:]) >= 0.9


def test_learner_bench_scores_milestones_resumes_and_refuses_other_settings(tmp_path, capsys):
    """`learner.py` at tiny budgets: scores at 0 and at each milestone, a rerun with a larger budget
    resumes from the saved state (the history goes on, nothing is scored twice), other settings are refused."""
    start = tmp_path / "start.pt"
    nets.save_checkpoint(start, nets.ConvPolicy(generals_env.N_MEMORY_CHANNELS, channels=8, n_shared=1, n_head=0), {})
    run = tmp_path / "arm_s0"
    flags = ["--run-dir", str(run), "--start", str(start), "--n-envs", "4", "--n-steps", "8",
             "--max-ticks", "30", "--eval-games", "4", "--eval-samples", "0,64", "--no-anneal-lr",
             "--no-progress", "--precision", "fp32", "--compile", "off"]
    assert learner.main(flags + ["--samples", "96"]) == 0
    record = json.loads((run / "learner.json").read_text())
    assert [p["samples"] for p in record["points"]] == [0, 64, 96]   # the start, a milestone, the end
    assert all(p["games"] == 4 and (run / p["policy"]).is_file() for p in record["points"])
    assert learner.main(flags + ["--samples", "160"]) == 0                 # a longer budget resumes
    record = json.loads((run / "learner.json").read_text())
    assert [p["samples"] for p in record["points"]] == [0, 64, 96, 160]
    state = nets.load_plain(run / "state.pt", "learner state")
    assert [r["iteration"] for r in state["history"]] == [1, 2, 3, 4, 5]
    assert "resuming" in capsys.readouterr().out
    assert learner.main(flags + ["--samples", "160", "--lr", "1e-3"]) == 1  # not the same run any more
    assert "--lr" in capsys.readouterr().err
    without_start = [f for f in flags if f not in ("--start", str(start))]   # a rerun: its record names the start
    assert learner.main(without_start + ["--samples", "160"]) == 0
    assert json.loads((run / "learner.json").read_text())["key"]["start"] == str(start)
    new_run = [flags[0], str(tmp_path / "new_s0"), *without_start[2:]]    # a new run names no default's
    assert learner.main(new_run + ["--samples", "96"]) == 1
    assert "--start is needed" in capsys.readouterr().err and not (tmp_path / "new_s0").exists()
    normalised = tmp_path / "norm_s0"    # return normalisation: its statistics resume with the run
    norm_flags = [flags[0], str(normalised), *flags[2:], "--norm-returns"]
    assert learner.main(norm_flags + ["--samples", "64"]) == 0
    scale = nets.load_plain(normalised / "state.pt", "learner state")["return_scale"]
    assert scale["count"] == 2 * 64 and scale["var"] > 0   # both seats of 4 games x 8 ticks x 2 iterations
    assert learner.main(norm_flags + ["--samples", "96"]) == 0
    assert nets.load_plain(normalised / "state.pt", "learner state")["return_scale"]["count"] == 2 * 96
    assert "norm_returns" not in json.loads((run / "learner.json").read_text())["key"]  # older runs keep their key
    stopped = tmp_path / "stop_s0"   # --stop-samples ends training early, the schedule still --samples'
    stop_flags = [f for f in flags if f != "--no-anneal-lr"]
    stop_flags[1] = str(stopped)
    assert learner.main(stop_flags + ["--samples", "320", "--stop-samples", "64"]) == 0
    history = nets.load_plain(stopped / "state.pt", "learner state")["history"]
    assert [r["samples"] for r in history] == [32, 64] and np.isclose(history[1]["lr"], 3e-4 * (1 - 1 / 10))
    import plots  # the arms tabulated: one row each, seeds and milestones, the curves; levers where scored
    assert plots.main(["ablation", str(tmp_path)]) == 0
    table = (tmp_path / "tables.md").read_text()
    assert all(f"| {arm} |" in table for arm in ("arm", "norm", "stop")) and (tmp_path / "curves.png").is_file()
    assert not (tmp_path / "levers.png").exists()   # no arm reached 1M samples
    arms = plots.read_learner_runs(tmp_path)
    assert plots.plot_levers(tmp_path / "levers.png", arms, samples=64) and (tmp_path / "levers.png").is_file()
    (run / "state.pt").write_bytes(b"not a checkpoint")
    assert learner.main(flags + ["--samples", "192"]) == 1
    assert "learner state" in capsys.readouterr().err


def test_the_ablation_table_says_which_seeds_ran_compiled_or_in_fp32():
    """How a run ran is not in its key: the table names it for all seeds, for some by number, or not at all."""
    import plots
    runs = [dict(seed=0, points=[dict(compiled=True, precision="bf16")] * 2),
            dict(seed=1, points=[dict(compiled=True, precision="fp32"), dict(compiled=False, precision="fp32")]),
            dict(seed=2, points=[dict(compiled=True, precision="fp32")])]
    assert plots.which_seeds(runs, "compiled", lambda p: p["compiled"]) == "; compiled: seeds 0 2"
    assert plots.which_seeds(runs, "fp32", lambda p: p["precision"] == "fp32") == "; fp32: seeds 1 2"
    assert plots.which_seeds(runs[2:], "fp32", lambda p: p["precision"] == "fp32") == "; fp32"
    assert plots.which_seeds(runs[:1], "fp32", lambda p: p["precision"] == "fp32") == ""
    assert plots.which_seeds(runs[1:2], "compiled", lambda p: p["compiled"]) == ""


def test_learner_bench_self_play_arms_and_shaping_terms(tmp_path, capsys):
    """--opponent self: both seats' trajectories are data (2 samples per game tick); self-one-seat: the
    same games with seat 1 played by a copy of the policy that follows it every iteration, 1 sample per
    tick; both are scored against FloBot; a checkpoint opponent (and --eval-opponent) enter the key by
    digest; --shaping-terms reaches the reward; a wrong name fails before any training."""
    start = tmp_path / "start.pt"
    nets.save_checkpoint(start, nets.ConvPolicy(generals_env.N_MEMORY_CHANNELS, channels=8, n_shared=1, n_head=0), {})
    common = dict(start=str(start), n_envs=4, n_steps=8, max_ticks=30, eval_games=4, eval_samples="0",
                  eval_minutes="", anneal_lr=False, progress=False, precision="fp32", compile="off", samples=128)
    both = learner.LearnerRun(learner.LearnerConfig(run_dir=str(tmp_path / "self_s0"), opponent="self",
                                            **dict(common, eval_samples="0,70")))
    record = both.train()
    assert [r["samples"] for r in both.history] == [64, 128]
    assert [p["samples"] for p in record["points"]] == [0, 128] and record["key"]["opponent"] == "self"
    assert all(p["games"] == 4 for p in record["points"])   # scored against FloBot
    one = learner.LearnerRun(learner.LearnerConfig(run_dir=str(tmp_path / "one_s0"), opponent="self-one-seat", **common))
    one.train()
    assert [r["samples"] for r in one.history] == [32, 64, 96, 128]
    trained, copied = one.net.state_dict(), one.opponent_net.state_dict()
    assert all(torch.equal(trained[k], copied[k]) for k in trained)   # seat 1 played the latest policy
    assert not all(torch.equal(trained[k], v) for k, v in nets.load_checkpoint(start)[0].state_dict().items())
    flobot_arm = learner.LearnerRun(learner.LearnerConfig(run_dir=str(tmp_path / "flobot_s0"), **common))
    assert "opponent" not in flobot_arm.key and "shaping_terms" not in flobot_arm.key  # the defaults keep the key
    land = learner.LearnerRun(learner.LearnerConfig(run_dir=str(tmp_path / "land_s0"), shaping_terms="land", **common))
    assert land.key["shaping_terms"] == "land" and land.reward_fn.terms == ("land",)   # of runs made before the flags
    frozen = learner.LearnerRun(learner.LearnerConfig(run_dir=str(tmp_path / "frozen_s0"), opponent=str(start),
                                              eval_opponent=str(start), **common))
    record = frozen.train()   # against a frozen checkpoint in seat 1, scored against it
    assert [r["samples"] for r in frozen.history] == [32, 64, 96, 128] and len(frozen.opponent_agents) == 1
    assert record["key"]["opponent_digest"] == record["key"]["eval_opponent_digest"] == nets.file_digest(start)
    assert learner.main(["--run-dir", str(tmp_path / "nobody_s0"), "--start", str(start),
                     "--eval-opponent", "nobody"]) == 1
    assert "unknown agent 'nobody'" in capsys.readouterr().err
    import plots   # the tables say whom the runs were scored against; a self-play milestone is 2 seats' samples
    assert [p["sample_mark"] for p in plots.read_learner_runs(tmp_path)["self"][0]["points"]] == [0, 70]
    assert plots.scored_against(plots.read_learner_runs(tmp_path)) == "each arm's --eval-opponent (its flags)"
    assert plots.scored_against({"a": [dict(key={})]}) == "FloBot"
    assert plots.scored_against({"a": [dict(key=dict(eval_opponent="runs/x/csp_5.pt"))]}) == "csp_5"
    assert learner.main(["--run-dir", str(tmp_path / "roads_s0"), "--start", str(start), "--shaping-terms",
                     "land,roads"]) == 1
    assert "roads" in capsys.readouterr().err


def test_the_maskable_ppo_cross_check_trains_the_same_network_and_scores_it(tmp_path, monkeypatch):
    pytest.importorskip("sb3_contrib", reason="the cross-check's own requirements: pip install -r bench/requirements.txt")
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "bench"))
    import maskable_ppo
    start = tmp_path / "start.pt"
    nets.save_checkpoint(start, nets.ConvPolicy(generals_env.N_MEMORY_CHANNELS, channels=8, n_shared=1, n_head=0), {})
    run = tmp_path / "sb3_s0"
    assert maskable_ppo.main(["--run-dir", str(run), "--start", str(start), "--n-envs", "4", "--n-steps", "8",
                              "--samples", "64", "--eval-samples", "0", "--eval-games", "2", "--max-ticks", "30",
                              "--no-anneal-lr", "--update-epochs", "1", "--n-minibatches", "4", "--precision",
                              "fp32"]) == 0
    record = json.loads((run / "learner.json").read_text())
    assert [p["samples"] for p in record["points"]] == [0, 64]
    before, after = (nets.load_checkpoint(run / p["policy"])[0] for p in record["points"])
    assert any((a != b).any() for a, b in zip(before.state_dict().values(), after.state_dict().values()))
    assert maskable_ppo.main(["--run-dir", str(run), "--start", str(start), "--ema-decay", "0.9"]) == 1


def test_a_gzipped_training_log_reads_as_its_csv(tmp_path):
    import gzip

    import plots
    rows = [dict(iteration=1, samples=2048, win_rate=0.25), dict(iteration=2, samples=4096, win_rate="nan")]
    nets.write_csv(tmp_path / "train.csv", rows)
    plain = plots.read_log(tmp_path / "train.csv")
    np.testing.assert_array_equal(plain["samples"], [2048, 4096])
    assert np.isnan(plain["win_rate"][1])
    (tmp_path / "train.csv.gz").write_bytes(gzip.compress((tmp_path / "train.csv").read_bytes()))
    (tmp_path / "train.csv").unlink()
    assert plots.find_log(tmp_path / "train.csv") == tmp_path / "train.csv.gz"
    zipped = plots.read_log(tmp_path / "train.csv")
    assert zipped.keys() == plain.keys() and all(np.array_equal(zipped[k], plain[k], equal_nan=True) for k in plain)
    (tmp_path / "train.csv.gz").unlink()
    with pytest.raises(FileNotFoundError, match="no training log"):
        plots.read_log(tmp_path / "train.csv")


def test_learner_sweep_runs_each_arm_and_seed_in_its_folder_and_says_what_is_wrong(tmp_path, capsys):
    """`learner.py sweep`: one folder per arm and seed, each the run its own command makes (the seed
    is the arm's --ppo-seed); a wrong arm or seed list is refused before anything trains."""
    import learner
    start = tmp_path / "start.pt"
    nets.save_checkpoint(start, nets.ConvPolicy(generals_env.N_MEMORY_CHANNELS, channels=8, n_shared=1, n_head=0), {})
    shared = ["--", "--start", str(start), "--n-envs", "4", "--n-steps", "8", "--max-ticks", "30", "--eval-games",
              "2", "--eval-samples", "0", "--samples", "32", "--no-progress", "--precision", "fp32", "--compile", "off"]
    root = tmp_path / "sweep"
    assert learner.main(["sweep", "--root", str(root), "--seeds", "0,3", "--arm", "lr1=--lr 1e-3",
                         "--arm", "base=", *shared]) == 0
    assert sorted(p.name for p in root.iterdir()) == ["base_s0", "base_s3", "lr1_s0", "lr1_s3"]
    keys = {p.name: json.loads((p / "learner.json").read_text())["key"] for p in root.iterdir()}
    assert keys["lr1_s3"]["ppo_seed"] == 3 and keys["lr1_s3"]["lr"] == 1e-3 and keys["base_s0"]["lr"] == 3e-4
    assert all(json.loads((p / "learner.json").read_text())["final"]["samples"] == 32 for p in root.iterdir())
    with pytest.raises(SystemExit):
        learner.main(["sweep", "--root", str(root), "--seeds", "0,x", "--arm", "a=", *shared])
    assert "--seeds must be comma-separated integers" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        learner.main(["sweep", "--root", str(root), "--arm", "=--lr 1e-3", *shared])
    assert "give NAME=FLAGS" in capsys.readouterr().err
