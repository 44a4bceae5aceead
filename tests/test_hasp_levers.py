"""HASP's levers (hasp.py, nets.HASPAgent): how long a pick lasts, whom it trains against, the
Nash-mixture route, and resuming a stage part-way; one known answer: facing a fixed sub-policy,
the high-level policy learns to pick that sub-policy's counter."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn as nn

import csp
import evaluate
import generals_env as ge
import hasp
import nets
import pipeline
import ppo
import rewards


class Always(nn.Module):
    """A stand-in sub-policy that always plays action ``action`` (of ``n_actions``)."""

    def __init__(self, action: int, n_actions: int):
        super().__init__()
        self.action, self.n_actions = action, n_actions

    def forward(self, obs):
        logits = torch.full((len(obs), self.n_actions), -1e4)
        logits[:, self.action] = 1e4
        return logits, torch.zeros(len(obs))


class RepeatedRPS:
    """A two-seat engine with GeneralsEnv's batched interface where each tick is a round of
    rock-paper-scissors (actions 0, 1, 2; 1 beats 0, 2 beats 1, 0 beats 2); a game lasts
    ``length`` ticks and is won by whoever won more rounds (reward +1 / -1 on its last tick)."""
    n_players, pass_action, n_channels = 2, 3, 1

    def __init__(self, n_envs: int, length: int):
        self.n_envs, self.length = n_envs, length
        self.tick, self.lead = np.zeros(n_envs, dtype=np.int64), np.zeros(n_envs, dtype=np.int64)

    def _observe(self):
        return (np.zeros((self.n_envs, 2, 1, 3, 3), dtype=np.int16),
                {"action_mask": np.ones((self.n_envs, 2, 4), dtype=bool), "winner": np.full(self.n_envs, -1),
                 "episode_ticks": np.zeros(self.n_envs, dtype=np.int64)})

    def reset(self, seed=None):
        self.tick[:], self.lead[:] = 0, 0
        return self._observe()

    def step(self, actions):
        a, b = actions[:, 0], actions[:, 1]
        self.lead += np.where((a - b) % 3 == 1, 1, np.where((b - a) % 3 == 1, -1, 0))
        self.tick += 1
        ended = self.tick >= self.length
        winner = np.where(ended & (self.lead > 0), 0, np.where(ended & (self.lead < 0), 1, -1))
        reward = np.stack([np.where(winner == 0, 1.0, np.where(winner == 1, -1.0, 0.0))] * 2, axis=1)
        reward[:, 1] *= -1
        terminated, ticks = ended & (winner >= 0), np.where(ended, self.tick, 0)
        truncated = ended & (winner < 0)
        self.tick[ended], self.lead[ended] = 0, 0
        obs, info = self._observe()
        info.update(winner=winner, episode_ticks=ticks)
        return obs, reward.astype(np.float32), terminated, truncated, info


def rps_bank() -> nets.SubPolicyBank:
    return nets.SubPolicyBank([Always(k, 4) for k in range(3)])  # rock, paper, scissors


@pytest.mark.parametrize("interval", [1, 4])
def test_facing_a_fixed_sub_policy_hasp_learns_to_pick_its_counter(interval, one_thread):
    """A game of ``interval`` rounds, one pick: each pick decides a game, so its value is known."""
    torch.manual_seed(0)
    bank = rps_bank()
    opponent = nets.PolicyAgent(Always(0, 4), 32, 1)  # always rock: paper (sub-policy 1) is the counter
    env = hasp.HASPEnv(RepeatedRPS(32, length=interval), bank, interval, opponent, rewards.GeneralsReward(0.0),
                       0.99)
    meta = nets.MetaPolicy(1, 3, channels=4)
    cfg = ppo.PPOConfig(seed=0, iterations=40, n_steps=8, update_epochs=4, lr=1e-2, ent_coef=0.0,
                        gamma=0.99 ** interval)
    history = ppo.train(env, meta, cfg, learner_seats=(0,), progress=False)
    picks = torch.softmax(meta(torch.zeros(1, 1, 3, 3, dtype=torch.int16))[0], -1)[0]
    assert picks[1] > 0.9, picks
    assert history[-1]["win_rate"] > 0.9


class RevealingRPS(RepeatedRPS):
    """RepeatedRPS whose observation shows the opponent's first move (planes at its action + 1)
    on the second tick of a game alone, and zeros on every other tick."""

    def reset(self, seed=None):
        self.shown = np.zeros(self.n_envs, dtype=np.int64)   # the opponent's last move + 1
        return super().reset(seed)

    def step(self, actions):
        self.shown = actions[:, 1] + 1
        return super().step(actions)

    def _observe(self):
        obs, info = super()._observe()
        second = self.tick == 1
        obs[second] = self.shown[second, None, None, None, None]
        return obs, info


@pytest.mark.parametrize("core", ["gru", "none"])
def test_a_recurrent_high_level_policy_answers_what_it_saw_earlier_in_the_game(core, one_thread):
    """Each game's opponent always plays one of rock, paper, scissors (drawn per game); it shows on
    the second of six rounds only. Remembering it and picking its counter every round after wins
    every game; a memoryless pick sees zeros on five rounds, where one fixed pick loses to a third
    of the opponents (about 2/3 of the games at best)."""
    torch.manual_seed(0)
    pool = nets.PoolAgent([nets.PolicyAgent(Always(k, 4), 32, 1) for k in range(3)], [1 / 3] * 3, 32, 1, seed=0)
    env = hasp.HASPEnv(RevealingRPS(32, length=6), rps_bank(), 1, pool, rewards.GeneralsReward(0.0), 0.99)
    meta = nets.MetaPolicy(1, 3, channels=8, core=core)
    cfg = ppo.PPOConfig(seed=0, iterations=60, n_steps=12, update_epochs=4, lr=1e-2, ent_coef=0.0, gamma=0.99)
    history = ppo.train(env, meta, cfg, learner_seats=(0,), progress=False)
    late = np.mean([row["win_rate"] for row in history[-10:]])
    if core == "gru":
        assert late > 0.9, late
    else:
        assert late < 0.8, late


def test_a_recurrent_high_level_policy_steps_as_its_sequence_and_saves_and_loads(tmp_path):
    torch.manual_seed(0)
    meta = nets.MetaPolicy(ge.N_CHANNELS, 3, channels=8, core="gru")
    obs = torch.randint(0, 5, (5, 4, ge.N_CHANNELS, 6, 7), dtype=torch.int16)
    starts = torch.zeros(5, 4, dtype=torch.bool)
    starts[2, 1] = True   # game 1 restarts at its third decision
    logits, value, memory = meta.sequence(obs, torch.zeros(4, 8), starts)
    assert logits.shape == (5, 4, 3) and value.shape == (5, 4) and memory.shape == (4, 8)
    step_memory = None
    for t in range(5):
        if t == 2:
            step_memory = step_memory.clone()
            step_memory[1] = 0.0
        step_logits, step_value, step_memory = nets.policy_step(meta, obs[t], step_memory)
        assert torch.allclose(step_logits, logits[t], atol=1e-5) and torch.allclose(step_value, value[t], atol=1e-5)
    with pytest.raises(ValueError, match="memory"):
        meta(obs[0])
    nets.save_checkpoint(tmp_path / "meta.pt", meta, {})
    loaded = nets.load_checkpoint(tmp_path / "meta.pt", "MetaPolicy")[0]
    assert nets.memory_size(loaded) == 8 and torch.equal(loaded.sequence(obs, torch.zeros(4, 8), starts)[0], logits)
    with pytest.raises(ValueError, match="core"):
        nets.MetaPolicy(ge.N_CHANNELS, 3, core="lstm")


def test_hasp_agent_steps_a_recurrent_high_level_policy_at_its_picks_and_forgets_at_a_game_end():
    torch.manual_seed(0)
    meta = nets.MetaPolicy(1, 2, channels=4, core="gru")
    agent = nets.HASPAgent(meta, nets.SubPolicyBank([Always(0, 4), Always(1, 4)]), 2, 0, interval=4)
    env = RepeatedRPS(2, length=100)
    obs, info = env.reset()
    obs = obs + 1   # a non-zero board, so that the memory moves off zero
    agent.act(env, obs, info["action_mask"])
    after_one = agent.meta_memory.clone()
    assert after_one.abs().sum() > 0
    for _ in range(3):   # ticks 2-4 keep the first pick: the memory waits for the next
        agent.act(env, obs, info["action_mask"])
    assert torch.equal(agent.meta_memory, after_one)
    agent.act(env, obs, info["action_mask"])   # the second pick
    expected = nets.policy_step(meta, torch.as_tensor(obs[:, 0]), after_one)[2]
    assert torch.allclose(agent.meta_memory, expected)
    agent.games_ended(np.array([True, False]))
    assert agent.meta_memory[0].abs().sum() == 0 and torch.equal(agent.meta_memory[1], expected[1])


def test_the_hardest_first_pool_draws_the_member_hasp_loses_to():
    """HASP always plays paper (sub-policy 1): it beats the rock member and loses to the scissors
    one, so its running scores go to 1 and 0 and the scissors member gets (1 - uniform) of the
    weight and the uniform share, 0.95 of the games."""
    members = [nets.PolicyAgent(Always(action, 4), 64, 1) for action in (0, 2)]  # rock, scissors
    pool = hasp.HardestFirstPool(members, 64, seed=0, rate=0.1, uniform=0.1)
    env = hasp.HASPEnv(RepeatedRPS(64, length=2), rps_bank(), 1, pool)
    env.reset()
    for _ in range(40):   # 20 games in each slot
        env.step(np.ones((64, 1), dtype=np.int64))
    assert pool.score[0] > 0.99 and pool.score[1] < 0.01
    assert np.allclose(pool.weights, [0.05, 0.95], atol=0.01)
    assert 0.85 < (pool.assignment == 1).mean() <= 1.0
    draws = hasp.HardestFirstPool(members, 64, seed=0)
    draws.record(np.ones(64, dtype=bool), np.full(64, -1))   # draws leave the scores at 0.5: uniform
    assert np.allclose(draws.score, 0.5) and np.allclose(draws.weights, 0.5)


def test_a_step_of_k_ticks_sums_their_discounted_rewards_and_ends_with_its_game():
    bank = rps_bank()
    opponent = nets.PolicyAgent(Always(0, 4), 2, 1)
    engine = RepeatedRPS(2, length=6)
    env = hasp.HASPEnv(engine, bank, 4, opponent, lambda env, r, term, trunc, info: r - 0.1, 0.5)
    obs, info = env.reset()
    assert obs.shape == (2, 1, 1, 3, 3) and info["action_mask"].shape == (2, 1, 3)
    _, reward, terminated, _, info = env.step(np.array([[1], [0]]))  # paper wins rounds, rock draws them
    assert engine.tick.tolist() == [4, 4] and not terminated.any()
    assert np.allclose(reward[:, 0], -0.1 * (1 + 0.5 + 0.25 + 0.125))
    # the game ends on its 6th tick, two ticks into the step: the step stops crediting there
    _, reward, terminated, truncated, info = env.step(np.array([[1], [0]]))
    assert terminated.tolist() == [True, False] and truncated.tolist() == [False, True]
    assert info["winner"].tolist() == [0, -1] and info["episode_ticks"].tolist() == [6, 6]
    assert np.allclose(reward[:, 0], [-0.1 + 0.5 * 0.9, -0.1 - 0.05])
    with pytest.raises(ValueError, match="at least one tick"):
        hasp.HASPEnv(engine, bank, 0)


class CountingMeta(nn.Module):
    """A high-level policy that always prefers sub-policy 1 and counts the rows it decides for."""

    def __init__(self):
        super().__init__()
        self.rows = 0

    def forward(self, obs):
        self.rows += len(obs)
        logits = torch.full((len(obs), 2), -1e4)
        logits[:, 1] = 0.0
        return logits, torch.zeros(len(obs))


@pytest.mark.parametrize("interval,picks", [(1, 10), (4, 3), (0, 1)])
def test_hasp_agent_picks_at_the_start_and_every_interval_ticks(interval, picks):
    meta = CountingMeta()
    agent = nets.HASPAgent(meta, nets.SubPolicyBank([Always(0, 4), Always(1, 4)]), 1, 0, interval=interval)
    env = RepeatedRPS(1, length=100)
    obs, info = env.reset()
    for _ in range(10):
        assert agent.act(env, obs, info["action_mask"])[0, 0] == 1
    assert meta.rows == picks and agent.choices.tolist() == [0, 10]
    agent.games_ended(np.array([True]))  # a new game: a fresh pick at once
    agent.act(env, obs, info["action_mask"])
    assert meta.rows == picks + 1


def test_random_ensemble_per_game_keeps_its_pick_through_the_game():
    bank = nets.SubPolicyBank([Always(k, 4) for k in range(3)])
    agent = nets.HASPAgent(None, bank, 64, 0, seed=0, interval=0)
    env = RepeatedRPS(64, length=100)
    obs, info = env.reset()
    first = agent.act(env, obs, info["action_mask"])[:, 0]
    for _ in range(20):
        assert (agent.act(env, obs, info["action_mask"])[:, 0] == first).all()
    assert len(set(first.tolist())) == 3


def test_mixture_policy_is_its_weights():
    mixture = nets.MixturePolicy([0.25, 0.75, 0.0])
    logits, value = mixture(torch.zeros(5, 1, 3, 3))
    assert torch.allclose(torch.softmax(logits, -1), torch.tensor([[0.25, 0.75, 0.0]] * 5))
    assert (value == 0).all()
    with pytest.raises(ValueError, match="summing to 1"):
        nets.MixturePolicy([0.5, 0.6])


def test_a_killed_ppo_stage_resumes_where_its_state_was_saved(quick_generals_run, tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    shutil.copytree(quick_generals_run, run_dir)
    monkeypatch.setattr(pipeline, "RESUME_EVERY", 2)
    args = ["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir), "--until", "csp_1",
            "--iterations", "5", "--force"]
    calls = []
    original = ppo.train

    def killed_after_three(*a, on_iteration=None, **k):   # the run is killed during iteration 4
        def hook(row, net, optimizer):
            if row["iteration"] == 4:
                raise KeyboardInterrupt
            return on_iteration(row, net, optimizer)
        calls.append(k["start_iteration"])
        return original(*a, on_iteration=hook, **k)
    monkeypatch.setattr(ppo, "train", killed_after_three)
    assert csp.main(args) == 130
    assert (run_dir / "csp_0.state.pt").is_file()   # saved after iteration 2 (every 2, not the last)
    shutil.copy(run_dir / "csp_0.state.pt", tmp_path / "saved.state.pt")
    monkeypatch.setattr(ppo, "train", original)
    resumed = []
    monkeypatch.setattr(ppo, "train", lambda *a, **k: resumed.append(k["start_iteration"]) or original(*a, **k))
    assert csp.main(args) == 0
    assert calls == [0] and resumed[0] == 2
    assert not (run_dir / "csp_0.state.pt").exists()
    log = (run_dir / "logs" / "csp_0.csv").read_text().splitlines()
    assert [int(line.split(",")[0]) for line in log[1:]] == [1, 2, 3, 4, 5]
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["stages"]["csp_0"]["samples"] == 5 * 8 * 16 * 2
    # a resume state saved under other flags (here 5 iterations, not 6) is not used
    shutil.copy(tmp_path / "saved.state.pt", run_dir / "csp_0.state.pt")
    resumed.clear()
    assert csp.main(args[:-2] + ["6", "--force"]) == 0
    assert resumed[0] == 0 and not (run_dir / "csp_0.state.pt").exists()


def test_hasp_trained_against_the_pool_with_a_pick_every_4_ticks(quick_generals_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(quick_generals_run, run_dir)
    args = ["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir), "--force",
            "--hasp-opponent", "pool", "--hasp-interval", "4", "--hasp-lr", "0.01"]
    assert hasp.main(args) == 0
    meta, metadata = nets.load_checkpoint(run_dir / "hasp_0.pt", expected_class="MetaPolicy")
    assert metadata["interval"] == 4 and metadata["config"]["hasp_opponent"] == "pool"
    # the high-level policy's own learning rate, not the sub-policies' (--lr)
    assert metadata["ppo_config"]["lr"] == 0.01 and metadata["config"]["lr"] == 3e-4
    assert metadata["samples"] == 2 * 8 * 16   # one seat learns: 8 games x 16 decisions per iteration
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["stages"]["hasp_0"]["key"]["hasp_interval"] == 4
    assert manifest["stages"]["hasp_0"]["key"]["hasp_lr"] == 0.01
    # the paper's settings keep the key they had before the levers existed, so older runs stay up to date:
    # a run's paper row (hasp_paper_<k>) has the key the 1M run gave its HASP seeds, made before the levers
    paper = pipeline.stage_key(pipeline.paper_config(pipeline.GeneralsConfig()), "hasp")
    assert not {"hasp_interval", "hasp_opponent", "meta_layers", "hasp_lr"} & set(paper) and "hasp_ent_coef" in paper
    older = json.loads((Path(__file__).parents[1] / "runs/generals_1m_value/manifest.json").read_text())
    assert paper == older["stages"]["hasp_0"]["key"]


def test_hasp_bench_scores_milestones_resumes_and_refuses_other_settings(quick_generals_run, tmp_path, capsys,
                                                                          monkeypatch, ppo_killed_in_iteration_3):
    """`hasp.py bench` at tiny budgets: scored at 0 and each milestone against every held-out agent and
    FloBot; a killed run resumes from its resume.pt, which is gone once the budget is spent."""
    arm = tmp_path / "pool_k4_s0"
    flags = ["bench", "--sub-run", str(quick_generals_run), "--run-dir", str(arm), "--hasp-opponent", "pool",
             "--hasp-interval", "4", "--n-envs", "4", "--n-steps", "4", "--max-ticks", "60", "--eval-games", "2",
             "--eval-samples", "0,128", "--samples", "256", "--no-progress", "--precision", "fp32"]
    original = ppo_killed_in_iteration_3
    assert hasp.main(flags) == 130
    assert nets.load_plain(arm / "resume.pt", "HASP benchmark state")["history"][-1]["iteration"] == 2
    monkeypatch.setattr(ppo, "train", original)
    assert hasp.main(flags) == 0
    assert "resuming" in capsys.readouterr().out and not (arm / "resume.pt").exists()
    trained = []   # a finished run is not trained again
    monkeypatch.setattr(ppo, "train", lambda *a, **k: trained.append(1))
    assert hasp.main(flags) == 0 and trained == []
    monkeypatch.setattr(ppo, "train", original)
    record = json.loads((arm / "bench.json").read_text())
    assert [p["ticks"] for p in record["points"]] == [0, 128, 256]   # 4 games x 4 decisions x 4 ticks per iteration
    assert [p["decisions"] for p in record["points"]] == [0, 32, 64]
    final = record["final"]
    assert set(final["against"]) == {"expand_left", "expand_right", "expand_more", "FloBot"}
    assert final["min_reward"] == min(r["mean_reward"] for r in final["against"].values())
    assert np.isclose(sum(final["against"]["FloBot"]["choices"]), 1.0)
    _, metadata = nets.load_checkpoint(arm / "hasp.pt", expected_class="MetaPolicy")
    assert metadata["interval"] == 4 and metadata["ticks"] == 256
    assert evaluate.agent_factory(str(arm / "hasp.pt"))(2, np.array([[0], [1]])).interval == 4
    assert hasp.main(flags + ["--hasp-interval", "2"]) == 1   # not the same arm
    assert "hasp_interval" in capsys.readouterr().err
    assert hasp.main([f for f in flags if f not in ("--sub-run", str(quick_generals_run))]) == 0   # its record's
    assert hasp.main(["bench", "--run-dir", str(tmp_path / "new_s0")]) == 1
    assert "--sub-run is needed" in capsys.readouterr().err
    assert hasp.main(["bench", "--sub-run", str(tmp_path / "nowhere"), "--run-dir", str(arm)]) == 1
    assert "no such run directory" in capsys.readouterr().err
    import plots  # the arms tabulated beside the sub-run's reference rows (here none yet), and their curves
    assert plots.main(["ablation", str(tmp_path)]) == 0
    table = (tmp_path / "tables.md").read_text()
    assert "hasp_opponent=pool, hasp_interval=4" in table and "has no reference rows" in table
    assert (tmp_path / "curves.png").stat().st_size > 1000


def test_plots_ablation_help_and_a_wrong_folder(capsys, tmp_path):
    import plots
    assert plots.main(["ablation", "--help"]) == 0
    assert "hasp.py bench" in capsys.readouterr().out
    assert plots.main(["ablation", str(tmp_path / "nope")]) == 2
    assert "no such folder" in capsys.readouterr().err


def test_best_sub_policy_per_opponent_on_a_hand_built_case():
    evaluations = {"csp_0": {"x": dict(mean_reward=-0.2, score=0.6), "y": dict(mean_reward=-0.9, score=0.3)},
                   "csp_1": {"x": dict(mean_reward=-0.5, score=0.5), "y": dict(mean_reward=-0.3, score=0.55)}}
    best = hasp.best_per_opponent(evaluations, ["csp_0", "csp_1"], ["x", "y"])
    assert best["x"]["agent"] == "csp_0" and best["y"]["agent"] == "csp_1"
    assert best["min"]["reward"] == -0.3   # a perfect per-game pick: -0.2 and -0.3, where either alone has -0.9 or -0.5


def test_the_lp_route_mixes_a_cycle_of_counters_evenly():
    """Three sub-policies where each beats the one before it (a rock-paper-scissors cycle, as a
    counter chain makes): the Nash mixture of their payoff matrix is uniform."""
    payoff = np.array([[0.0, -0.4, 0.4], [0.4, 0.0, -0.4], [-0.4, 0.4, 0.0]])
    mixture, value = evaluate.solve_nash(payoff)
    assert np.allclose(mixture, 1 / 3, atol=1e-6) and abs(value) < 1e-9


def test_a_high_level_policy_on_the_clones_shared_layers_sees_what_the_clone_sees():
    torch.manual_seed(0)
    clone = nets.ConvPolicy(ge.N_MEMORY_CHANNELS, channels=8, n_shared=3, n_head=1)
    meta = nets.MetaPolicy.from_clone(clone, 5, channels=6, n_layers=1)
    obs = torch.as_tensor(ge.GeneralsEnv(3, seed=0, memory=True).reset()[0][:, 0])
    assert torch.equal(meta.shared(torch.log1p(obs.float().clamp(min=0))), clone.features(obs))
    logits, value = meta(obs)
    assert logits.shape == (3, 5) and value.shape == (3,)
    rebuilt = nets.MetaPolicy(**meta.kwargs)   # a checkpoint rebuilds it from its kwargs
    assert rebuilt.load_state_dict(meta.state_dict()) is not None
    assert "shared_channels" not in nets.MetaPolicy(ge.N_CHANNELS, 4).kwargs   # older checkpoints' kwargs unchanged
    with pytest.raises(ValueError, match="plain-trunk"):
        nets.MetaPolicy.from_clone(nets.ConvPolicy(ge.N_CHANNELS, channels=8, trunk="board"), 5)


def test_the_opponent_summary_says_where_each_side_s_land_lies_on_a_hand_built_board(tmp_path):
    obs = torch.zeros(1, ge.N_MEMORY_CHANNELS, 5, 6, dtype=torch.int16)
    plane = {name: i for i, name in enumerate(ge.OBS_PLANES)}
    memory = {name: ge.N_CHANNELS + i for i, name in enumerate(ge.MEMORY_PLANES)}
    obs[0, plane["own"], 0, 0:2] = 1                       # own: 2 tiles, top-left
    obs[0, plane["enemy"], 4, 5] = 1                       # enemy: 1 visible tile bottom-right ...
    obs[0, memory["remembered_enemy"], 2, 4] = 1           # ... and 1 remembered on the middle row, right
    obs[0, plane["own_land"]], obs[0, plane["enemy_land"]] = 2, 3
    obs[0, plane["own_total_army"]], obs[0, plane["enemy_total_army"]] = 9, 20
    obs[0, memory["tick"]] = 40
    summary = nets.opponent_summary(obs)[0]
    assert summary.shape == (nets.N_SUMMARY,)
    # own: left, right, top, bottom; enemy: the same (the middle row of 5 is in neither half)
    assert summary[:8].tolist() == [1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.5]
    assert summary[8:].tolist() == pytest.approx(np.log1p([2, 3, 9, 20, 40]).tolist())
    classic = nets.opponent_summary(obs[:, :ge.N_CHANNELS])[0]   # no memory: the visible enemy alone
    assert classic[4:8].tolist() == [0.0, 1.0, 0.0, 1.0]
    meta = nets.MetaPolicy(ge.N_MEMORY_CHANNELS, 3, channels=4, n_layers=1, summary=True)
    logits, value = meta(obs)
    assert logits.shape == (1, 3) and value.shape == (1,)
    nets.save_checkpoint(tmp_path / "meta.pt", meta, {})
    loaded = nets.load_checkpoint(tmp_path / "meta.pt", "MetaPolicy")[0]
    assert loaded.kwargs["summary"] and torch.equal(loaded(obs)[0], logits)
    assert "summary" not in nets.MetaPolicy(ge.N_CHANNELS, 3).kwargs   # older checkpoints' kwargs


def test_the_payoff_table_names_each_best_response_and_its_gain_over_the_best_single_sub_policy():
    import plots
    # a: beats b by 20 points of score and loses to c by 10; b beats c by 40 (payoff = 2 * score - 1)
    payoff = [[0.0, 0.4, -0.2], [-0.4, 0.0, 0.8], [0.2, -0.8, 0.0]]
    text = "\n".join(plots.payoff_table(payoff, ["a", "b", "c"]))
    # row means (the diagonal at 50): a 53.3, b 56.7, c 40.0 -> b does best against the pool
    assert "| a | - | 70.0 | 40.0 | 53.3 |" in text and "| b | 30.0 | - | 90.0 | 56.7 |" in text
    assert "| best response | c 60.0 | a 70.0 | b 90.0 | - |" in text
    # over b: +30 against a (60 - 30), +20 against b (70 - 50), 0 against c; mean 16.7
    assert "| its gain over b | 30.0 | 20.0 | 0.0 | 16.7 |" in text and "16.7 points more than b alone" in text
