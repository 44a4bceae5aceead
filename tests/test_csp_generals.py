"""The generals half of csp.py: rewards, evaluation games, demonstrations, and the --quick pipeline."""
import json
import os

import numpy as np
import pytest
import torch

import csp
import flobot
import generals_env as ge
import ppo
from generals_env import GENERAL, NEUTRAL, PLAIN


def two_player_board(owner_rows):
    owner = np.array(owner_rows, dtype=np.int8)
    kind = np.zeros_like(owner)
    army = np.where(owner >= 0, 2, 0).astype(np.int32)
    return kind, owner, army


def test_region_masks():
    assert csp.region_mask("top", 4, 3).sum() == 6 and csp.region_mask("top", 4, 3)[:2].all()
    assert csp.region_mask("left", 4, 4)[:, :2].all() and not csp.region_mask("left", 4, 4)[:, 2:].any()
    assert csp.region_mask("right", 4, 5)[:, 3:].all() and csp.region_mask("right", 4, 5).sum() == 8
    assert csp.region_mask("all", 3, 3).all()
    with pytest.raises(ValueError, match="region"):
        csp.region_mask("bottom", 4, 4)


def test_reward_is_the_papers_plus_the_achievement_change():
    env = ge.GeneralsEnv(1, height=4, width=4, seed=0)
    kind, owner, army = two_player_board([[0, -1, -1, -1], [-1, -1, -1, -1], [-1, -1, -1, -1], [-1, -1, -1, 1]])
    kind[0, 0], kind[3, 3] = GENERAL, GENERAL
    army[0, 0], army[3, 3] = 9, 1
    env.set_state(kind[None], owner[None], army[None], np.array([1]))
    shaping = csp.GeneralsReward(0.005, region="top", coef=0.1)
    no_end = np.zeros(1, bool)
    first = shaping(env, np.zeros((1, 2), np.float32), no_end, no_end, {})
    assert np.allclose(first, -0.005)                       # no previous count yet: penalty only
    env.step(np.array([[ge.encode_action(0, 0, ge.RIGHT, False, 4), env.pass_action]]))  # +1 top tile
    second = shaping(env, np.zeros((1, 2), np.float32), no_end, no_end, {})
    assert np.allclose(second, [[-0.005 + 0.1, -0.005]])
    plain = csp.GeneralsReward(0.005)
    ended = plain(env, np.array([[1.0, -1.0]], np.float32), np.ones(1, bool), no_end, {})
    assert ended.tolist() == [[1.0, -1.0]]                  # the game's end is not penalised


def test_play_games_alternates_seats_and_counts_the_papers_reward():
    cfg = csp.GeneralsConfig(max_ticks=60, progress=False)
    result = csp.play_games(csp.agent_factory("idle"), csp.agent_factory("idle"), 6, cfg, seed=0)
    assert (result["wins"], result["draws"], result["losses"]) == (0, 6, 0)
    assert result["score"] == 0.5 and result["mean_ticks"] == 60
    assert np.allclose(result["rewards"], -0.005 * 60)
    cfg = csp.GeneralsConfig(max_ticks=400, progress=False)
    strong = csp.play_games(csp.agent_factory("flobot"), csp.agent_factory("idle"), 4, cfg, seed=1)
    assert strong["wins"] == 4 and strong["score"] == 1.0
    # +1 on the winning tick, -0.005 on every tick before it
    assert np.allclose(strong["rewards"], 1 - 0.005 * (np.array(strong["ticks"]) - 1))
    weak = csp.play_games(csp.agent_factory("idle"), csp.agent_factory("flobot"), 4, cfg, seed=1)
    assert weak["losses"] == 4
    assert np.allclose(weak["rewards"], -1 - 0.005 * (np.array(weak["ticks"]) - 1))


def test_discounted_returns_match_a_plain_sum():
    for n, last in ((1, 1.0), (5, -1.0), (40, -0.005)):
        rewards = [-0.005] * (n - 1) + [last]
        expected = sum(0.99 ** k * r for k, r in enumerate(rewards))
        assert np.isclose(csp.discounted_returns(np.array(n), np.array(last), 0.005, 0.99), expected)


def test_demonstration_value_targets_are_the_games_returns():
    cfg = csp.GeneralsConfig(demo_games=1, demo_random_games=0, max_ticks=400, gamma=0.99, progress=False)
    demos = csp.collect_demonstrations(cfg)
    returns = demos["returns"].numpy()
    assert (np.diff(demos["tick"].numpy()) == 1).all()          # one game, tick by tick
    assert sorted(returns[-1].round(6).tolist()) == [-1.0, 1.0]  # FloBot captured FloBot
    assert np.allclose(returns[:-1], -0.005 + 0.99 * returns[1:], atol=1e-5)


def test_demonstrations_rebuild_the_observations_seen_in_play(tmp_path):
    cfg = csp.GeneralsConfig(demo_games=2, demo_random_games=2, max_ticks=80, progress=False)
    demos = csp.collect_demonstrations(cfg)
    assert demos["expert"][:, 0].any() and demos["expert"][:, 1].any()
    assert (demos["expert"].sum(1) >= 1).all()
    # FloBot never moves before tick 24 (its opening), then its executed moves are legal.
    early = (demos["tick"] < 24)[:, None] & demos["expert"]
    assert (demos["actions"][early] == ge.pass_action(12, 12)).all()
    assert (demos["actions"][~early & demos["expert"]] != ge.pass_action(12, 12)).any()
    obs, mask, actions, returns = csp.expert_samples(demos, chunk=37)
    assert len(obs) == len(actions) == len(returns) == int(demos["expert"].sum())
    assert obs.shape[1:] == (ge.N_CHANNELS, 12, 12) and mask.gather(1, actions[:, None]).all()

    # Replaying the first game's recorded states gives the same planes as a direct observation.
    env = ge.GeneralsEnv(1, seed=0)
    i = int(np.flatnonzero(demos["tick"].numpy() == 30)[0])
    o, info = env.set_state(*(demos[k][i:i + 1].numpy() for k in ("kind", "owner", "army", "tick")))
    seat = int(np.flatnonzero(demos["expert"][i].numpy())[0])
    row = int(demos["expert"][:i].sum()) + (0 if seat == 0 or not demos["expert"][i, 0] else 1)
    assert (obs[row].numpy() == o[0, seat]).all()
    path = tmp_path / "demos.pt"
    csp.save_demonstrations(path, demos, {"seed": 0})
    loaded, key = csp.load_demonstrations(path)
    assert key == {"seed": 0} and all(torch.equal(loaded[k], demos[k]) for k in csp.DEMO_KEYS)
    path.write_bytes(b"garbage")
    with pytest.raises(ppo.CheckpointError, match="demos.pt"):
        csp.load_demonstrations(path)


def test_quick_pipeline_makes_every_artefact_and_skips_done_stages(quick_generals_run, capsys):
    run_dir = quick_generals_run
    names = ["bc", "csp_0", "csp_1", "csp_2", "csp_3", "heldout_expand_left", "heldout_expand_right",
             "heldout_expand_more", "selfplay_0", "vs_csp123"] + [f"selfplay_0_round{r}" for r in range(4)]
    cfg = csp.GeneralsConfig(quick=True, progress=False).resolved()
    mtimes = {}
    for name in names:
        path = run_dir / f"{name}.pt"
        net, metadata = ppo.load_checkpoint(path, expected_class="ConvPolicy")
        assert metadata["config"]["quick"] is True
        result = csp.play_games(csp.agent_factory("net", net), csp.agent_factory("random", seed=0), 2, cfg, seed=5)
        assert result["games"] == 2
        mtimes[name] = os.stat(path).st_mtime_ns
    results = json.loads((run_dir / "csp_results.json").read_text())
    assert {"bc_vs_flobot", "bc_vs_random", "csp_1_vs_csp_0", "csp_3_vs_csp_2",
            "bc_vs_csp_0", "bc_vs_csp_2"} <= set(results["evaluations"])
    assert set(results["table3"]) == {"1", "2", "3"}
    assert set(results["stage_seconds"]) == set(names) and all(t > 0 for t in results["stage_seconds"].values())
    for shares in results["heldout_land"].values():
        assert abs(shares["left"] + shares["right"] - 1) < 1e-9 and abs(shares["top"] + shares["bottom"] - 1) < 1e-9
    assert (run_dir / "logs" / "csp_1.csv").exists()
    # A rerun finds every stage done and retrains nothing.
    assert csp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir)]) == 0
    assert all(os.stat(run_dir / f"{n}.pt").st_mtime_ns == t for n, t in mtimes.items())
    # A self-play run killed in its last round retrains that round and nothing before it.
    (run_dir / "selfplay_0.pt").unlink()
    (run_dir / "selfplay_0_round3.pt").unlink()
    assert csp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir)]) == 0
    assert all(os.stat(run_dir / f"selfplay_0_round{r}.pt").st_mtime_ns == mtimes[f"selfplay_0_round{r}"]
               for r in range(3))
    rounds = [ppo.load_checkpoint(run_dir / f"selfplay_0_round{r}.pt")[1]["samples"] for r in range(4)]
    assert ppo.load_checkpoint(run_dir / "selfplay_0.pt")[1]["samples"] == sum(rounds)
    # --curve-rounds trains seed 0 on past the baseline's rounds and leaves the baseline as it was.
    baseline_mtime = os.stat(run_dir / "selfplay_0.pt").st_mtime_ns
    assert csp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir),
                     "--curve-rounds", "1"]) == 0
    extra, metadata = ppo.load_checkpoint(run_dir / "selfplay_0_round4.pt", expected_class="ConvPolicy")
    assert metadata["samples"] == rounds[-1] and not (run_dir / "selfplay_1_round4.pt").exists()
    assert os.stat(run_dir / "selfplay_0.pt").st_mtime_ns == baseline_mtime
    # Retraining a round drops the extra rounds that continued the old one (and the session's
    # shared run goes back to the default rounds).
    (run_dir / "selfplay_0_round3.pt").unlink()
    assert csp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir)]) == 0
    assert (run_dir / "selfplay_0_round3.pt").exists() and not (run_dir / "selfplay_0_round4.pt").exists()
    assert not (run_dir / "logs" / "selfplay_0_round4.csv").exists()
    assert csp.main(["--game", "generals", "--quick", "--run-dir", str(run_dir), "--curve-rounds", "-1"]) == 1
    assert "--curve-rounds >= 0" in capsys.readouterr().err


def test_stage_keys_name_real_config_fields_and_nest():
    names = {f.name for f in csp.dataclasses.fields(csp.GeneralsConfig)}
    chain = [csp.DEMO_FIELDS, csp.BC_FIELDS, csp.PPO_FIELDS, csp.SELFPLAY_FIELDS]
    assert all(set(fields) <= names for fields in chain)
    assert all(set(a) < set(b) for a, b in zip(chain, chain[1:]))   # a later stage depends on the earlier ones
    assert "eval_games" not in csp.SELFPLAY_FIELDS and "device" not in csp.SELFPLAY_FIELDS
