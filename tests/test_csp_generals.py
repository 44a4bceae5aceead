"""The generals half of csp.py: rewards, evaluation games, demonstrations, and the --quick pipeline."""
import dataclasses
import json
import os

import numpy as np
import pytest
import torch

import csp
import evaluate
import flobot
import generals_env as ge
import pipeline
import plots
import nets
import options
import ppo
import rewards
from pipeline import GeneralsConfig
from generals_env import GENERAL


def two_player_board(owner_rows):
    owner = np.array(owner_rows, dtype=np.int8)
    kind = np.zeros_like(owner)
    army = np.where(owner >= 0, 2, 0).astype(np.int32)
    return kind, owner, army


def test_region_masks():
    assert rewards.region_mask("top", 4, 3).sum() == 6 and rewards.region_mask("top", 4, 3)[:2].all()
    assert rewards.region_mask("left", 4, 4)[:, :2].all() and not rewards.region_mask("left", 4, 4)[:, 2:].any()
    assert rewards.region_mask("right", 4, 5)[:, 3:].all() and rewards.region_mask("right", 4, 5).sum() == 8
    assert rewards.region_mask("all", 3, 3).all()
    assert rewards.region_mask("bottom", 5, 2)[3:].all() and rewards.region_mask("bottom", 5, 2).sum() == 4
    with pytest.raises(ValueError, match="region"):
        rewards.region_mask("middle", 4, 4)


def test_achievement_styles_on_a_hand_built_board():
    env = ge.GeneralsEnv(1, height=4, width=4, seed=0)
    # seat 0 holds the top row and (1, 0); seat 1 holds (1, 1), (3, 3) and the city at (1, 3)
    kind, owner, army = two_player_board([[0, 0, 0, 0], [0, 1, -1, 1], [-1, -1, -1, -1], [-1, -1, -1, 1]])
    kind[0, 0], kind[3, 3], kind[1, 3], kind[2, 2] = GENERAL, GENERAL, ge.CITY, ge.CITY   # (2, 2) is neutral
    army[0, 0], army[0, 1], army[1, 0], army[0, 2] = 30, 7, 3, 50
    env.set_state(kind[None], owner[None], army[None], np.array([5]))
    stat = lambda style: rewards.achievement(env, style)[0].tolist()  # noqa: E731
    assert stat("top") == [5, 2] and stat("bottom") == [0, 1] and stat("all") == [5, 3]
    # 0's tiles next to 1's land: (0, 1), (1, 0), (0, 3); 1's next to 0's: (1, 1), (1, 3). No general is touched.
    assert stat("rush") == [3, 2]
    assert stat("cities") == [0, rewards.CITY_TILES]
    # army on the general's tile and its 4-neighbours that one owns: 30 + 7 + 3 for 0; 1 for 1
    assert stat("defence") == [40 / rewards.ARMY_PER_TILE, 2 / rewards.ARMY_PER_TILE]
    owner[2, 3] = 0      # seat 0 reaches the tile above seat 1's general: found and under attack
    env.set_state(kind[None], owner[None], army[None], np.array([6]))
    assert stat("rush") == [4 + rewards.FOUND_GENERAL_TILES, 3]
    with pytest.raises(ValueError, match="style"):
        rewards.achievement(env, "turtle")
    with pytest.raises(ValueError, match="style"):
        rewards.GeneralsReward(0.005, style="turtle")


def test_an_annealed_style_bonus_pays_coef_per_unit_gained():
    env = ge.GeneralsEnv(1, height=4, width=4, seed=0)
    kind, owner, army = two_player_board([[0, -1, -1, -1], [-1, -1, -1, -1], [-1, -1, -1, -1], [-1, -1, -1, 1]])
    kind[0, 0], kind[3, 3], kind[0, 1] = GENERAL, GENERAL, ge.CITY
    owner[0, 1], army[0, 0], army[0, 1] = -1, 20, 2
    env.set_state(kind[None], owner[None], army[None], np.array([1]))
    reward = rewards.GeneralsReward(0.0, style="cities", coef=0.1)
    no_end = np.zeros(1, bool)
    reward(env, np.zeros((1, 2), np.float32), no_end, no_end, {})
    reward.coef = 0.05                                          # what csp.py's anneal does between steps
    env.step(np.array([[ge.encode_action(0, 0, ge.RIGHT, False, 4), env.pass_action]]))  # takes the city
    assert np.allclose(reward(env, np.zeros((1, 2), np.float32), no_end, no_end, {}), [[0.05 * rewards.CITY_TILES, 0]])


def test_reward_is_the_papers_plus_the_achievement_change():
    env = ge.GeneralsEnv(1, height=4, width=4, seed=0)
    kind, owner, army = two_player_board([[0, -1, -1, -1], [-1, -1, -1, -1], [-1, -1, -1, -1], [-1, -1, -1, 1]])
    kind[0, 0], kind[3, 3] = GENERAL, GENERAL
    army[0, 0], army[3, 3] = 9, 1
    env.set_state(kind[None], owner[None], army[None], np.array([1]))
    shaping = rewards.GeneralsReward(0.005, style="top", coef=0.1)
    no_end = np.zeros(1, bool)
    first = shaping(env, np.zeros((1, 2), np.float32), no_end, no_end, {})
    assert np.allclose(first, -0.005)                       # no previous count yet: penalty only
    env.step(np.array([[ge.encode_action(0, 0, ge.RIGHT, False, 4), env.pass_action]]))  # +1 top tile
    second = shaping(env, np.zeros((1, 2), np.float32), no_end, no_end, {})
    assert np.allclose(second, [[-0.005 + 0.1, -0.005]])
    plain = rewards.GeneralsReward(0.005)
    ended = plain(env, np.array([[1.0, -1.0]], np.float32), np.ones(1, bool), no_end, {})
    assert ended.tolist() == [[1.0, -1.0]]                  # the game's end is not penalised


def test_potential_is_the_army_land_and_city_balance():
    env = ge.GeneralsEnv(1, height=4, width=4, seed=0)
    kind, owner, army = two_player_board([[0, 0, -1, -1], [-1, -1, -1, -1], [-1, -1, -1, -1], [-1, -1, -1, 1]])
    kind[0, 0], kind[3, 3], kind[0, 1], kind[2, 2] = GENERAL, GENERAL, ge.CITY, ge.CITY  # one city each side's
    army[0, 0], army[0, 1], army[3, 3] = 14, 2, 10                                       # and one neutral
    env.set_state(kind[None], owner[None], army[None], np.array([5]))
    phi = rewards.potential(env)
    army_term, land_term, city_term = (0.3 * min(1.0, np.log(16 / 10) / np.log(1.6)),
                                       0.3 * min(1.0, np.log(2) / np.log(1.3)), 0.4 * (1 - 0) / 2)
    expected = army_term + land_term + city_term
    assert np.allclose(phi, [[expected, -expected]])
    assert np.allclose(rewards.potential(env, ["land"]), [[land_term, -land_term]])   # one term, its own weight
    assert np.allclose(rewards.potential(env, ("army", "cities")), [[army_term + city_term, -army_term - city_term]])
    shaped = rewards.GeneralsReward(0.0, shaping=1.0, gamma=0.9, terms="cities")   # the first step: gamma Phi - 0
    no_end = np.zeros(1, bool)
    assert np.allclose(shaped(env, np.zeros((1, 2), np.float32), no_end, no_end, {}), [[0.9 * city_term, -0.9 * city_term]])
    with pytest.raises(ValueError, match="army, land, cities.*roads"):
        rewards.GeneralsReward(0.0, shaping=1.0, terms="land,roads")
    with pytest.raises(ValueError, match="got land, land"):
        rewards.GeneralsReward(0.0, shaping=1.0, terms="land,land")
    with pytest.raises(ValueError, match="1v1"):
        rewards.potential(ge.GeneralsEnv(1, n_players=3, seed=0))


@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_potential_shaping_sums_to_zero_over_every_game(gamma):
    """gamma Phi(s') - Phi(s) with Phi = 0 at the end telescopes: each game's discounted sum of the
    shaping is -Phi(s_0) = 0, so the shaped return equals the paper's return (Ng et al. 1999)."""
    env = ge.GeneralsEnv(8, max_ticks=60, seed=3)
    plain, shaped = rewards.GeneralsReward(0.005), rewards.GeneralsReward(0.005, shaping=1.0, gamma=gamma)
    mover = ge.RandomLegalMover(seed=3)
    obs, info = env.reset(seed=3)
    discount, total, finished, nonzero = np.ones(8), np.zeros((8, 2)), [], 0
    for _ in range(200):
        obs, reward, terminated, truncated, info = env.step(mover(info["action_mask"]))
        extra = shaped(env, reward, terminated, truncated, info) - plain(env, reward, terminated, truncated, info)
        nonzero += int((np.abs(extra) > 1e-6).any())
        total += discount[:, None] * extra
        discount *= gamma
        ended = terminated | truncated
        finished += list(total[ended])
        total[ended], discount[ended] = 0.0, 1.0
    assert len(finished) >= 16 and nonzero > 100
    assert np.allclose(finished, 0.0, atol=1e-4)


def test_match_alternates_seats_and_counts_the_papers_reward():
    result = evaluate.match("idle", "idle", 6, seed=0, max_ticks=60)
    assert (result["wins"], result["draws"], result["losses"]) == (0, 6, 0)
    assert result["score"] == 0.5 and result["mean_ticks"] == 60
    assert result["mean_reward"] == pytest.approx(-0.005 * 60)
    env = evaluate.maps(4, 1, 0, 400)
    out = evaluate.play(env, [flobot.FloBotAgent(4, np.arange(4)[:, None] % 2),
                              flobot.IdleAgent(4, 1 - np.arange(4)[:, None] % 2)])
    seat = np.arange(4) % 2
    assert (out["winner"] == seat).all() and out["terminated"].all()
    # +1 on the winning tick, -0.005 on every tick before it; the loser -1 and the same penalties
    assert np.allclose(out["reward"][np.arange(4), seat], 1 - 0.005 * (out["ticks"] - 1))
    assert np.allclose(out["reward"][np.arange(4), 1 - seat], -1 - 0.005 * (out["ticks"] - 1))
    strong = evaluate.match("flobot", "idle", 4, seed=1)
    assert strong["wins"] == 4 and strong["win_rate"] == 1.0 and strong["win_ci"][0] > 0.39
    weak = evaluate.match("idle", "flobot", 4, seed=1)
    assert weak["losses"] == 4 and weak["mean_reward"] == pytest.approx(-1 - 0.005 * (weak["mean_ticks"] - 1))


def test_discounted_returns_match_a_plain_sum():
    for n, last in ((1, 1.0), (5, -1.0), (40, -0.005)):
        rewards = [-0.005] * (n - 1) + [last]
        expected = sum(0.99 ** k * r for k, r in enumerate(rewards))
        assert np.isclose(csp.discounted_returns(np.array(n), np.array(last), 0.005, 0.99), expected)


def test_demonstration_value_targets_are_the_games_returns():
    cfg = GeneralsConfig(demo_games=1, demo_random_games=0, max_ticks=400, gamma=0.99, progress=False)
    demos = csp.collect_demonstrations(cfg)
    tick, returns = demos["tick"].numpy(), demos["returns"].numpy()
    assert (tick[0::2] == tick[1::2]).all() and (np.diff(tick[0::2]) == 1).all()  # both seats, tick by tick
    assert sorted(returns[-2:].round(6).tolist()) == [-1.0, 1.0]                  # FloBot captured FloBot
    for seat in (0, 1):
        r = returns[seat::2]
        assert np.allclose(r[:-1], -0.005 + 0.99 * r[1:], atol=1e-5)


def test_shaped_value_targets_are_the_discounted_sum_of_the_reward_ppo_trains_on():
    # The warm start's critic targets must be what PPO's critic estimates under --shaping:
    # replay the same FloBot games step by step through GeneralsReward and discount its rewards.
    cfg = GeneralsConfig(gamma=0.99, shaping=0.7, max_ticks=150, progress=False)
    seat = (np.arange(3) % 2)[:, None]
    make = lambda: ge.GeneralsEnv(3, max_ticks=150, autoreset=False, seed=11, memory=True)  # noqa: E731
    players = lambda: [flobot.FloBotAgent(3, seat), flobot.FloBotAgent(3, 1 - seat)]  # noqa: E731
    demos = csp.record_games(cfg, make(), players(), np.ones((3, 2), dtype=bool), 0)
    targets = csp.value_targets({k: torch.from_numpy(np.asarray(v)) for k, v in demos.items()}, cfg).numpy()
    env, agents, reward_fn = make(), players(), rewards.GeneralsReward(0.005, shaping=0.7, gamma=0.99)
    obs, info = env.reset()
    tick_rewards = []  # (n_envs, 2) per tick, zero once a game has ended
    while info["active"].any():
        active, actions = info["active"], np.full((3, 2), env.pass_action, dtype=np.int64)
        for agent in agents:
            agent.place(agent.act(env, obs, info["action_mask"], active), actions)
        obs, reward, terminated, truncated, info = env.step(actions)
        tick_rewards.append(np.where(active[:, None], reward_fn(env, reward, terminated, truncated, info), 0.0))
        for agent in agents:
            agent.games_ended((terminated | truncated) & active)
    tick_rewards = np.array(tick_rewards)
    checked = 0
    for game in range(3):
        for player in (0, 1):
            mine = (demos["game"] == game) & (demos["seat"] == player)
            for k, tick in zip(np.flatnonzero(mine)[::25], demos["tick"][mine][::25]):
                expected = sum(0.99 ** i * r for i, r in enumerate(tick_rewards[tick:, game, player]))
                assert targets[k] == pytest.approx(expected, abs=1e-4)
                checked += 1
    assert checked > 6 and np.abs(demos["potential"]).max() > 0.1   # the shaping term is really there


def test_the_warm_starts_key_depends_on_shaping_only_when_its_value_head_is_fitted():
    base = GeneralsConfig(progress=False, bc_value_coef=0.0)
    assert pipeline.bc_key(base) == pipeline.bc_key(csp.dataclasses.replace(base, shaping=0.3))
    fitted = csp.dataclasses.replace(base, bc_value_coef=0.5)
    assert pipeline.bc_key(fitted) != pipeline.bc_key(csp.dataclasses.replace(fitted, shaping=0.3))


@pytest.mark.parametrize("observation", ["classic", "memory"])
def test_demonstrations_are_flobots_seats_with_their_observations(observation):
    cfg = GeneralsConfig(demo_games=2, demo_random_games=2, max_ticks=80, progress=False, observation=observation)
    demos = csp.collect_demonstrations(cfg)
    obs, mask, actions, tick = demos["obs"], demos["mask"], demos["actions"], demos["tick"]
    channels = ge.N_CHANNELS if observation == "classic" else ge.N_MEMORY_CHANNELS
    assert obs.shape[1:] == (channels, 12, 12) and obs.dtype == torch.int16
    assert len(obs) == len(mask) == len(actions) == len(tick) == len(demos["returns"])
    assert mask.gather(1, actions[:, None]).all()                  # every recorded action was legal
    # FloBot never moves before tick 24 (its opening), then its executed moves are legal moves.
    assert (actions[tick < 24] == ge.pass_action(12, 12)).all()
    assert (actions[tick >= 24] != ge.pass_action(12, 12)).any()
    # 2 FloBot-vs-FloBot games give two seats a tick, 2 against the random mover one: 3 x 2 x 80 ticks at most
    assert 2 * 80 < len(obs) <= 6 * 80
    if observation == "memory":
        assert (obs[:, ge.N_CHANNELS] == tick[:, None, None]).all()  # the absolute tick plane


NAMES = ["bc", "csp_0", "csp_1", "csp_2", "csp_3", "heldout_expand_left", "heldout_expand_right",
         "heldout_expand_more", "selfplay_0", "vs_csp123"] + [f"selfplay_0_round{r}" for r in range(4)]


def test_quick_pipeline_makes_every_artefact_and_records_it(quick_generals_run):
    run_dir = quick_generals_run
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["game"] == "generals" and manifest["config"]["iterations"] == 2
    assert manifest["members"]["sub_policies"] == [f"csp_{i}.pt" for i in range(4)]
    assert manifest["members"]["curve"] == ["bc.pt"] + [f"selfplay_0_round{r}.pt" for r in range(4)]
    for name in NAMES:
        net, metadata = nets.load_checkpoint(run_dir / f"{name}.pt", expected_class="ConvPolicy")
        record = manifest["stages"][name]
        assert record["files"] == {f"{name}.pt": nets.file_digest(run_dir / f"{name}.pt")}
        assert metadata["config"]["iterations"] == 2 and record["seconds"] > 0
    assert manifest["stages"]["csp_2"]["inputs"].keys() == {"bc.pt", "csp_1.pt"}
    rounds = [manifest["stages"][f"selfplay_0_round{r}"]["samples"] for r in range(4)]
    assert manifest["stages"]["selfplay_0"]["samples"] == sum(rounds) > 0
    results = json.loads((run_dir / "results.json").read_text())["csp"]
    assert [g["generation"] for g in results["chain"]] == [1, 2, 3] and set(results["table3"]) == {"1", "2", "3"}
    assert results["bc"]["vs_flobot"]["games"] == 8
    for shares in results["heldout_land"].values():
        assert abs(shares["left"] + shares["right"] - 1) < 1e-9 and abs(shares["top"] + shares["bottom"] - 1) < 1e-9
    evaluations = json.loads((run_dir / "evaluations.json").read_text())
    assert evaluations["csp_3 vs csp_2"]["inputs"].keys() == {"csp_3.pt", "csp_2.pt"}
    assert (run_dir / "logs" / "csp_1.csv").exists()
    points = np.load(run_dir / "tsne_inputs.npz")["points"]
    assert points.shape[:2] == (4, 4)


def test_quick_rerun_keeps_done_stages_and_retrains_only_what_changed(quick_generals_run, tmp_path, capsys):
    run_dir = tmp_path / "run"
    os.system(f"cp -r {quick_generals_run} {run_dir}")
    quick = ["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir)]
    mtimes = {n: os.stat(run_dir / f"{n}.pt").st_mtime_ns for n in NAMES}
    evaluations = (run_dir / "evaluations.json").read_bytes()
    assert csp.main(quick) == 0                      # everything is up to date: nothing retrains or replays
    lines = capsys.readouterr().out.splitlines()     # the run first, then a line per group of stages
    assert lines[0].startswith(f"generals run in {run_dir}: ") and len(lines) <= 20
    assert "  sub-policies: up to date (reused csp_0 .. csp_3, 4 stages)" in lines
    assert all(os.stat(run_dir / f"{n}.pt").st_mtime_ns == t for n, t in mtimes.items())
    assert (run_dir / "evaluations.json").read_bytes() == evaluations
    # A self-play run killed in its last round retrains that round and what follows it, nothing before.
    (run_dir / "selfplay_0.pt").unlink()
    (run_dir / "selfplay_0_round3.pt").unlink()
    assert csp.main(quick) == 0
    assert all(os.stat(run_dir / f"selfplay_0_round{r}.pt").st_mtime_ns == mtimes[f"selfplay_0_round{r}"]
               for r in range(3))
    assert os.stat(run_dir / "csp_3.pt").st_mtime_ns == mtimes["csp_3"]
    # A flag that differs from the run's stops, naming it; --force accepts it and retrains only what it changes.
    assert csp.main(quick + ["--curve-rounds", "1"]) == 1
    assert "--curve-rounds 1 (the run has 0)" in capsys.readouterr().err
    baseline = os.stat(run_dir / "selfplay_0.pt").st_mtime_ns
    assert csp.main(quick + ["--curve-rounds", "1", "--force"]) == 0
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["members"]["curve"][-1] == "selfplay_0_round4.pt" and manifest["config"]["curve_rounds"] == 1
    assert os.stat(run_dir / "selfplay_0.pt").st_mtime_ns == baseline
    assert not (run_dir / "selfplay_1_round4.pt").exists()
    # A stage's file changed by hand (or corrupt) stops the run, naming it; --force rebuilds it, and a
    # retrained predecessor invalidates what was trained from it.
    nets.save_checkpoint(run_dir / "csp_2.pt", nets.load_checkpoint(run_dir / "csp_1.pt")[0], {"seconds": 1.0})
    assert csp.main(quick + ["--curve-rounds", "1"]) == 1
    assert "csp_2.pt in" in capsys.readouterr().err
    assert os.stat(run_dir / "csp_3.pt").st_mtime_ns == mtimes["csp_3"]
    assert csp.main(quick + ["--curve-rounds", "1", "--force"]) == 0
    assert os.stat(run_dir / "csp_2.pt").st_mtime_ns != mtimes["csp_2"]
    assert os.stat(run_dir / "csp_3.pt").st_mtime_ns != mtimes["csp_3"]
    assert os.stat(run_dir / "csp_1.pt").st_mtime_ns == mtimes["csp_1"]
    assert csp.main(quick + ["--curve-rounds", "-1", "--force"]) == 1
    assert "--curve-rounds must be >= 0, got -1" in capsys.readouterr().err


def test_stage_keys_come_from_the_fields_tags_and_nest():
    chain = [options.key_fields(GeneralsConfig, stage) for stage in ("bc", "ppo", "selfplay")]
    assert {"seed", "demo_games", "channels"} <= set(chain[0]) and "lr" not in chain[0]
    assert all(set(a) < set(b) for a, b in zip(chain, chain[1:]))   # a later stage depends on the earlier ones
    hasp_key = options.key_fields(GeneralsConfig, "hasp")
    assert {"hasp_ent_coef", "seed", "lr"} <= set(hasp_key) and not {"channels", "iterations"} & set(hasp_key)
    runtime = options.runtime_fields(GeneralsConfig)
    assert {"run_dir", "threads", "eval_games"} <= runtime and not runtime & set(chain[-1] + hasp_key)
    before = options.later_values(GeneralsConfig)
    assert before["core"] == "none" and before["n_minibatches"] == 4 and "seed" not in before
    cfg = GeneralsConfig(core="gru")
    assert pipeline.stage_key(cfg, "bc")["core"] == "gru" and "core" not in pipeline.stage_key(GeneralsConfig(), "bc")
    with pytest.raises(ValueError, match="no field of GeneralsConfig is in the key of stage 'pp'"):
        pipeline.stage_key(cfg, "pp")   # a misspelt stage: never an empty key


def test_shadow_flobot_labels_what_flobot_plays_when_the_player_is_flobot():
    cfg = GeneralsConfig(max_ticks=120, progress=False)
    labelled = csp.shadow_labels(cfg, flobot.FloBotAgent, 4, seed=3)
    env = ge.GeneralsEnv(4, max_ticks=120, autoreset=False, seed=3 * 7919, memory=cfg.observation == "memory")
    seat = (np.arange(4) % 2)[:, None]
    played = csp.record_games(cfg, env, [flobot.FloBotAgent(4, seat), flobot.FloBotAgent(4, 1 - seat)],
                              np.concatenate([seat == 0, seat == 1], axis=1), 2 * 10 ** 6)
    assert len(labelled["actions"]) == len(played["actions"]) > 4 * 24
    assert (labelled["actions"].numpy() == played["actions"]).all()
    assert (labelled["obs"].numpy() == played["obs"]).all()
    assert (labelled["actions"] != ge.pass_action(12, 12)).any()


def test_dagger_adds_the_clones_states_to_the_warm_start(tmp_path):
    run = pipeline.Run.open(GeneralsConfig, "generals", dict(
        quick=True, run_dir=str(tmp_path), progress=False, dagger_rounds=1, dagger_games=2, bc_patience=1))
    facts = csp.build_bc(run)
    assert facts["dagger_samples"] > 2 * 20 and facts["demonstration_samples"] > 0
    assert nets.load_checkpoint(tmp_path / "bc.pt")[1]["samples"] == facts["demonstration_samples"] + facts["dagger_samples"]


def test_until_bc_stops_after_the_warm_start_and_its_evaluation(tmp_path):
    assert csp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(tmp_path),
                     "--observation", "memory", "--until", "bc"]) == 0
    assert sorted(p.name for p in tmp_path.glob("*.pt")) == ["bc.pt"]
    results = json.loads((tmp_path / "results.json").read_text())["csp"]
    assert list(results) == ["bc"] and 0 < results["bc"]["imitation"]["accuracy"] <= 1
    assert nets.load_checkpoint(tmp_path / "bc.pt")[0].kwargs["in_channels"] == ge.N_MEMORY_CHANNELS
    assert plots.main(["--game", "generals", "--run-dir", str(tmp_path)]) == 0
    assert "| FloBot | 8 |" in (tmp_path / "tables.md").read_text()


def test_only_builds_the_named_sections_and_keeps_the_others_results(quick_generals_run, tmp_path, capsys):
    import shutil
    for name in ("bc.pt", "manifest.json", "evaluations.json", "results.json"):
        shutil.copy(quick_generals_run / name, tmp_path / name)
    assert csp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(tmp_path), "--only", "selfplay"]) == 0
    assert sorted(p.name for p in tmp_path.glob("*.pt")) == ["bc.pt", "selfplay_0.pt"] + [
        f"selfplay_0_round{r}.pt" for r in range(4)]
    results = json.loads((tmp_path / "results.json").read_text())["csp"]
    assert results == json.loads((quick_generals_run / "results.json").read_text())["csp"]  # the chain's kept
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["members"]["selfplay"] == ["selfplay_0.pt"]
    for flags, message in ((["--only", "selfplay,foo"], "--only takes a comma-separated list"),
                           (["--only", "csp", "--until", "bc"], "give --only or --until, not both")):
        capsys.readouterr()
        assert csp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(tmp_path), *flags]) == 1
        assert message in capsys.readouterr().err
    # a run whose Table 3 is not built yet: plots.py names the section to build
    results = json.loads((tmp_path / "results.json").read_text())
    del results["csp"]["table3"]
    (tmp_path / "results.json").write_text(json.dumps(results))
    assert plots.main(["--game", "generals", "--run-dir", str(tmp_path)]) == 1
    assert "has no table3 results; run python csp.py --game generals (or --only table3) first" in capsys.readouterr().err


def test_ppo_ablation_runs_share_a_seed_policy_and_plots_tabulate_them(quick_generals_run, tmp_path, capsys):
    """--until csp_1 trains one generation; --seed-policy gives every arm the same csp_0; plots.py
    ablation makes one row per arm over its seeds."""
    import shutil
    seed_policy = quick_generals_run / "csp_0.pt"
    for arm, seed, flags in (("default", 0, []), ("default", 1, []), ("shaped", 0, ["--shaping", "0.5", "--kl-coef",
                                                                                    "0.1", "--no-anneal-lr"])):
        run_dir = tmp_path / f"{arm}_s{seed}"
        run_dir.mkdir()
        for name in ("bc.pt", "manifest.json"):
            shutil.copy(quick_generals_run / name, run_dir / name)
        assert csp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir), "--until",
                         "csp_1", "--seed-policy", str(seed_policy), "--ppo-seed", str(seed), "--force", *flags]) == 0
        assert sorted(p.name for p in run_dir.glob("*.pt")) == ["bc.pt", "csp_0.pt", "csp_1.pt"]
        assert (run_dir / "csp_0.pt").read_bytes() == seed_policy.read_bytes()
        chain = json.loads((run_dir / "results.json").read_text())["csp"]["chain"]
        assert len(chain) == 1 and {"vs_predecessor", "start_vs_predecessor", "vs_flobot"} <= set(chain[0])
    # the two default seeds trained differently; the KL arm logged its distance to the clone
    weights = [nets.load_checkpoint(tmp_path / f"default_s{s}/csp_1.pt")[0].state_dict() for s in (0, 1)]
    assert any(not torch.equal(a, b) for a, b in zip(weights[0].values(), weights[1].values()))
    assert "nan" not in (tmp_path / "shaped_s0/logs/csp_1.csv").read_text().splitlines()[-1].split(",")[8]
    assert csp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(tmp_path / "clone_s0"),
                     "--until", "bc"]) == 0  # a warm-start arm: its own table
    capsys.readouterr()
    assert plots.main(["ablation", str(tmp_path)]) == 0
    table = (tmp_path / "tables.md").read_text()
    assert "### Warm-start levers" in table and "| clone | - | 1 |" in table
    assert "| default | - | 2 |" in table
    assert "| shaped | anneal_lr=False, kl_coef=0.1, shaping=0.5 | 1 |" in table
    assert (tmp_path / "curves.png").stat().st_size > 0
    bad = tmp_path / "bad_s0"
    bad.mkdir()
    shutil.copy(quick_generals_run / "manifest.json", bad / "manifest.json")
    shutil.copy(quick_generals_run / "bc.pt", bad / "bc.pt")
    assert csp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(bad), "--until", "csp_1",
                     "--seed-policy", str(tmp_path / "missing.pt"), "--force"]) == 1
    assert "--seed-policy" in capsys.readouterr().err


def test_heldout_from_takes_another_runs_test_agents_as_they_are(quick_generals_run, tmp_path):
    run_dir = tmp_path / "other"
    flags = ["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir),
             "--heldout-from", str(quick_generals_run)]
    assert csp.main(flags + ["--until", "bc"]) == 0
    assert csp.main(flags + ["--only", "heldout"]) == 0
    manifest = json.loads((run_dir / "manifest.json").read_text())
    for name in csp.HELD_OUT:
        file = f"heldout_{name}.pt"
        assert (run_dir / file).read_bytes() == (quick_generals_run / file).read_bytes()
        assert manifest["stages"][f"heldout_{name}"]["samples"] == 0   # copied, not trained
    assert manifest["members"]["heldout"] == {name: f"heldout_{name}.pt" for name in csp.HELD_OUT}
    assert csp.main(flags[:-1] + [str(tmp_path / "nowhere"), "--only", "heldout", "--force"]) == 1


def test_every_ppo_lever_reaches_the_pipeline_and_keys_stay_as_they_were_at_its_default():
    cfg = pipeline.GeneralsConfig(clip_coef=0.1, value_lr_scale=3.0, lr_warmup=5, adv_keep=0.5, target_kl=0.02)
    ppo_cfg = csp.generals_ppo_config(cfg, seed=7, iterations=3)
    assert ppo_cfg.target_kl == 0.02 and ppo_cfg.compile is False   # --compile auto is resolved by the run
    assert csp.generals_ppo_config(pipeline.GeneralsConfig(), 7, 3).target_kl is None   # 0: no early stop
    assert csp.generals_ppo_config(pipeline.GeneralsConfig(compile="on"), 7, 3).compile is True
    assert (ppo_cfg.clip_coef, ppo_cfg.value_lr_scale, ppo_cfg.lr_warmup, ppo_cfg.adv_keep) == (0.1, 3.0, 5, 0.5)
    assert ppo_cfg.seed == 7 and ppo_cfg.iterations == 3 and ppo_cfg.n_minibatches == cfg.n_minibatches
    key = pipeline.stage_key(cfg, "ppo")
    assert key["clip_coef"] == 0.1 and key["value_lr_scale"] == 3.0
    default = pipeline.stage_key(pipeline.GeneralsConfig(), "ppo")
    assert not {"clip_coef", "value_lr_scale", "lr_warmup", "adv_keep", "target_kl", "vf_coef"} & set(default)


def test_a_stage_flag_named_like_a_ppo_setting_declares_the_setting_it_feeds():
    """ppo.config_of reads only tagged fields: a flag named like a PPOConfig setting but untagged
    would be silently ignored. Only the seed and --compile are the stages' own, derived at the call
    (and the HASP benchmark's --gamma, a tick's discount: its PPO's is gamma ** interval)."""
    import learner
    settings = {f.name for f in dataclasses.fields(ppo.PPOConfig)}
    for config_cls, derived in ((pipeline.RPSConfig, set()), (pipeline.GeneralsConfig, set()),
                                (pipeline.HASPBenchConfig, {"gamma"}), (learner.LearnerConfig, set())):
        untagged = {f.name for f in dataclasses.fields(config_cls) if f.name in settings
                    and not set(ppo.PPO_ROLES.values()) & set(f.metadata)}
        assert untagged <= {"seed", "compile", *derived}, config_cls.__name__
        tagged = {f.metadata[tag] for f in dataclasses.fields(config_cls) for tag in ppo.PPO_ROLES.values()
                  if tag in f.metadata}
        assert tagged <= settings, config_cls.__name__

    @dataclasses.dataclass
    class Misnamed:
        rate: float = options.option(1.0, "a rate", ppo="learning_rate")
    with pytest.raises(TypeError, match="Misnamed names PPO settings PPOConfig does not have: learning_rate"):
        ppo.config_of(Misnamed())
    rps = ppo.config_of(pipeline.RPSConfig(lr=0.1, n_steps=3, iterations=9, ent_coef=0.5), seed=4)   # csp.py's RPS stage
    assert (rps.lr, rps.n_steps, rps.iterations, rps.ent_coef, rps.seed) == (0.1, 3, 9, 0.5, 4)


def test_a_benchmark_reuses_a_stage_setting_with_its_own_default_and_keys():
    """options.reused declares a setting once: the benchmark's field has the stage config's help,
    limits and PPO tags, its own default, never the stage's keys or ``before``; a tag given as None
    is dropped, and a field the source lacks is refused by name."""
    import learner
    source = {f.name: f for f in dataclasses.fields(GeneralsConfig)}
    bench = {f.name: f for f in dataclasses.fields(pipeline.HASPBenchConfig)}
    assert bench["hasp_interval"].metadata["help"] == source["hasp_interval"].metadata["help"]
    assert (bench["hasp_interval"].default, source["hasp_interval"].default) == (1, 16)
    assert bench["hasp_interval"].metadata["keys"] == () and "before" not in bench["hasp_interval"].metadata
    assert source["hasp_interval"].metadata["before"] == 1 and "hasp" in source["hasp_interval"].metadata["keys"]
    assert "ppo" in source["n_steps"].metadata and "ppo" not in bench["n_steps"].metadata   # dropped by None
    assert bench["n_steps"].metadata["hasp_ppo"] == "n_steps" and bench["n_steps"].metadata["minimum"] == 1
    learner_lr = next(f for f in dataclasses.fields(learner.LearnerConfig) if f.name == "lr")
    assert learner_lr.metadata["group"] == "ppo" and learner_lr.metadata["ppo"] == "lr"
    with pytest.raises(TypeError, match="GeneralsConfig has no field 'learning_rate' to reuse"):
        options.reused(GeneralsConfig, "learning_rate")


def test_one_table_of_sections_names_what_csp_builds_and_what_until_takes():
    assert list(csp.SECTION_BUILDS) == list(pipeline.GENERALS_SECTIONS)
    until = next(f for f in dataclasses.fields(GeneralsConfig) if f.name == "until").metadata["choices"]
    assert until == ["bc", "csp_1", *pipeline.GENERALS_SECTIONS, "all"]
