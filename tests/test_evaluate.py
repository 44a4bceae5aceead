"""evaluate.py's command line, as outside checks use it, on a tiny run of the tests' own
(conftest.tiny_generals_run: untrained networks, so that a remade default run changes nothing here)."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import evaluate
import flobot
import generals_env
import nets
import pipeline
import replays

pytestmark = pytest.mark.usefixtures("one_thread")  # tiny nets: threads only add contention


def test_a_hasp_checkpoint_plays_a_match_and_prints_a_side_as_json(tiny_generals_run, capsys):
    """No general falls within 60 ticks on seed 3's maps: both games are draws at the tick cap, worth
    half a point each, and A's reward is the step penalty of each of the 60 ticks (-0.005 each)."""
    hasp_0 = str(tiny_generals_run / "hasp_0.pt")
    assert evaluate.main(["match", hasp_0, "flobot", "--games", "2", "--seed", "3", "--max-ticks", "60",
                          "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert list(result) == ["a", "b", "games", "wins", "draws", "losses", "score", "win_rate", "mean_reward"]
    assert (result["a"], result["b"], result["games"]) == (hasp_0, "flobot", 2)
    assert (result["wins"], result["draws"], result["losses"]) == (0, 2, 0)
    assert (result["score"], result["win_rate"]) == (0.5, 0.0)
    assert result["mean_reward"] == pytest.approx(-0.3)
    shares = evaluate.match(hasp_0, "flobot", 1, seed=3, max_ticks=20)["choices"]  # its picks, per sub-policy
    assert len(shares) == 3 and min(shares) > 0 and sum(shares) == pytest.approx(1.0)


# A's outcome in each of ten games, as match must count them: 6 wins, 2 draws, 2 losses
OUTCOMES = "WWLDWWLWDW"
A_REWARD = {"W": 1.0, "D": -0.5, "L": -1.0}


def _play_known_outcomes(monkeypatch):
    """evaluate.play replaced by games whose results are set by hand: game g (counted over the
    batches) ends at tick 100 + 2g with A's OUTCOMES[g], A sitting in seat g % 2 as match promises;
    the other seat's reward is 7, which no count of A's side may include."""
    played = [0]

    def play(env, agents, step_penalty=0.005, on_step=None, on_ended=None, recorder=None):
        games = played[0] + np.arange(env.n_envs)
        played[0] += env.n_envs
        seat_a = games % 2
        outcome = np.array([OUTCOMES[g] for g in games])
        winner = np.where(outcome == "W", seat_a, np.where(outcome == "L", 1 - seat_a, -1))
        reward = np.full((env.n_envs, 2), 7.0)
        reward[np.arange(env.n_envs), seat_a] = [A_REWARD[o] for o in outcome]
        return dict(winner=winner, ticks=100 + 2 * games, terminated=winner >= 0, reward=reward)
    monkeypatch.setattr(evaluate, "play", play)


def test_match_counts_a_side_of_games_with_known_outcomes(monkeypatch, capsys):
    """Score 7/10 (6 wins and 2 draws at half a point), win rate 6/10 with its 95% Wilson interval
    (0.3127, 0.8318), mean reward (6 - 2 x 0.5 - 2) / 10 = 0.3, mean length 109 ticks; the
    half-widths are 1.96 x the standard error: sqrt(1.6 / 9 / 10) for the scores, sqrt(7.6 / 9 / 10)
    for the rewards. The same in batches of 4 and in one batch."""
    _play_known_outcomes(monkeypatch)
    result = evaluate.match("flobot", "idle", 10, seed=0, batch=4)
    assert (result["games"], result["wins"], result["draws"], result["losses"]) == (10, 6, 2, 2)
    assert result["score"] == pytest.approx(0.7) and result["score_ci"] == pytest.approx(0.261333, abs=1e-6)
    assert result["win_rate"] == pytest.approx(0.6)
    assert result["win_ci"] == pytest.approx([0.3127, 0.8318], abs=1e-4)
    assert result["mean_reward"] == pytest.approx(0.3) and result["reward_ci"] == pytest.approx(0.5696, abs=1e-4)
    assert result["mean_ticks"] == pytest.approx(109.0)
    _play_known_outcomes(monkeypatch)
    assert evaluate.main(["match", "flobot", "idle", "--games", "10", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == dict(a="flobot", b="idle", games=10, wins=6, draws=2, losses=2,
                                                      score=pytest.approx(0.7), win_rate=pytest.approx(0.6),
                                                      mean_reward=pytest.approx(0.3))
    _play_known_outcomes(monkeypatch)
    assert evaluate.main(["match", "flobot", "idle", "--games", "10"]) == 0
    assert ("flobot vs idle: score 70.0% +- 26.1% (W/D/L 6/2/2), reward +0.300 +- 0.570, 109 ticks"
            in capsys.readouterr().out)


def test_match_is_reproducible_and_seats_alternate(tiny_generals_run, tmp_path):
    """The same seed gives the same result and the same moves, game for game; A (csp_1) sits in
    seat 0 in game 0 and in seat 1 in game 1."""
    a, ensemble = str(tiny_generals_run / "csp_1.pt"), f"random-ens:{tiny_generals_run}"
    first = evaluate.match(a, ensemble, 2, seed=5, max_ticks=80, replays=tmp_path / "first")
    assert first == evaluate.match(a, ensemble, 2, seed=5, max_ticks=80, replays=tmp_path / "again")
    for g in range(2):
        name = f"5_{g:04d}.gioreplay"
        replay = replays.load_replay(tmp_path / "first" / name)
        assert replay.moves and (tmp_path / "again" / name).read_bytes() == (tmp_path / "first" / name).read_bytes()
        assert replay.usernames[g % 2] == "csp_1" and replay.usernames[1 - g % 2] == ensemble


def save_passer(path: Path) -> None:
    """A ConvPolicy whose most likely legal action is always the pass (move logits 0, pass logit 10)."""
    net = nets.ConvPolicy(generals_env.N_CHANNELS, channels=4, n_shared=1, n_head=0)
    with torch.no_grad():
        for p in (net.move_logits.weight, net.move_logits.bias, net.pass_logit.weight):
            p.zero_()
        net.pass_logit.bias.fill_(10.0)
    nets.save_checkpoint(path, net, {})


def test_imitation_scores_a_checkpoint_on_flobots_states(tmp_path, capsys):
    """A network that always passes is right exactly where FloBot passed: its accuracy is FloBot's
    share of passes over both seats of every tick of the same two games, counted here."""
    save_passer(tmp_path / "passer.pt")
    counts = dict(samples=0, passes=0)

    def count(env, obs, info, actions, active):
        counts["samples"] += actions[active].size
        counts["passes"] += int((actions[active] == env.pass_action).sum())
    evaluate.play(evaluate.maps(2, 0, 0, 120), [flobot.FloBotAgent(2, (0, 1))], on_step=count)
    assert 0 < counts["passes"] < counts["samples"]
    assert evaluate.main(["imitation", str(tmp_path / "passer.pt"), "--games", "2", "--seed", "0",
                          "--max-ticks", "120", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == dict(accuracy=pytest.approx(counts["passes"] / counts["samples"]),
                                                      samples=counts["samples"])
    against_random = evaluate.imitation(str(tmp_path / "passer.pt"), 2, 0, 120, against="random")
    assert 24 < against_random["samples"] <= 2 * 120  # FloBot's seat only
    assert against_random["moves"] > 0 and against_random["move_accuracy"] == 0.0  # never a move right
    assert against_random["accuracy"] * against_random["samples"] == pytest.approx(
        against_random["samples"] - against_random["moves"])  # every pass right


def test_bad_specs_and_flags_are_one_line_errors(capsys, tmp_path, tiny_generals_run):
    assert evaluate.main(["match", "flobot", "nobody", "--games", "2"]) == 1
    assert "unknown agent 'nobody'" in capsys.readouterr().err
    assert evaluate.main(["match", "flobot", str(tmp_path / "missing.pt")]) == 1
    assert "missing.pt does not exist" in capsys.readouterr().err
    assert evaluate.main(["match", "flobot", "idle", "--games", "0"]) == 1
    assert "--games must be at least 1" in capsys.readouterr().err
    assert evaluate.main(["imitation", str(tiny_generals_run / "hasp_0.pt"), "--games", "1"]) == 1
    assert "holds a MetaPolicy, expected a ConvPolicy" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["match", "flobot"])


def test_match_errors_come_before_any_game_and_name_the_problem(capsys, tmp_path):
    assert evaluate.main(["match", "flobot", "idle", "--preset", "3v3"]) == 1
    captured = capsys.readouterr()
    assert captured.err == "error: unknown map preset '3v3'; choose None (paper 12x12) or '1v1'\n"
    assert "game" not in captured.out  # no progress bar before the error
    assert evaluate.main(["match", "flobot", "idle", "--gif", str(tmp_path / "no_such_folder" / "g.gif")]) == 1
    assert f"folder {tmp_path / 'no_such_folder'} does not exist" in capsys.readouterr().err
    assert evaluate.main(["imitation", "flobot"]) == 1
    assert "imitation scores a ConvPolicy checkpoint (.pt)" in capsys.readouterr().err


def test_the_game_loop_reports_games_as_they_end_and_the_text_labels_its_intervals(capsys):
    ended = []
    env = evaluate.maps(6, 2, 0, 150)
    out = evaluate.play(env, [evaluate.agent_factory("flobot")(6, 0), evaluate.agent_factory("random")(6, 1)],
                        on_ended=ended.append)
    assert sum(ended) == 6 and len(ended) == len(set(out["ticks"].tolist()))  # one report per tick some ended
    assert evaluate.main(["match", "flobot", "idle", "--games", "2", "--max-ticks", "20"]) == 0
    assert "(+-: 95% intervals)" in capsys.readouterr().out


def test_gif_says_who_is_who_and_who_won(tmp_path, capsys):
    path = tmp_path / "game.gif"
    assert evaluate.main(["match", "flobot", "idle", "--games", "1", "--max-ticks", "30", "--gif", str(path)]) == 0
    from PIL import Image
    with Image.open(path) as gif:
        assert gif.n_frames == 15 + 1  # every second tick, then the last board
        gif.seek(gif.n_frames - 1)
        assert gif.info["duration"] >= 900  # held for about a second
    frames = []

    class Capture(evaluate.GifRecorder):
        def frame(self, note="playing"):
            frames.append(f"{self.caption()}\n{note}")
            return super().frame(note)
    recorder = Capture(evaluate.maps(1, 0, 0, 30), "flobot", "idle", None)
    recorder.save(tmp_path / "x.gif", {"winner": evaluate.np.array([-1])})
    assert frames == ["red: flobot\nblue: idle\na draw at the tick cap"]


def test_greedy_spec_plays_the_masked_argmax_of_its_network(tmp_path):
    torch.manual_seed(0)
    net = nets.ConvPolicy(generals_env.N_CHANNELS, channels=8, n_shared=1, n_head=1)
    nets.save_checkpoint(tmp_path / "net.pt", net, {})
    env = generals_env.GeneralsEnv(6, seed=3)
    obs, info = env.reset()
    for _ in range(25):   # armies to move: several legal actions per board
        obs, _, _, _, info = env.step(np.full((6, 2), env.pass_action))
    seats = np.array([[0], [1], [0], [1], [0], [1]])
    actions = evaluate.agent_factory(f"greedy:{tmp_path / 'net.pt'}")(6, seats).act(env, obs, info["action_mask"])
    rows = np.arange(6)
    with torch.no_grad():
        logits = net(torch.as_tensor(obs[rows, seats[:, 0]]))[0]
    mask = torch.as_tensor(info["action_mask"][rows, seats[:, 0]])
    assert actions[:, 0].tolist() == logits.masked_fill(~mask, -torch.inf).argmax(-1).tolist()


def test_greedy_spec_plays_the_most_likely_action(tiny_generals_run):
    """greedy:PATH is deterministic where the same checkpoint played plainly samples: on the same
    boards, under three random states, the greedy agent's actions never change and the sampling
    agent's do (an untrained network's policy is nearly uniform over the legal moves)."""
    bc = tiny_generals_run / "bc.pt"
    env = generals_env.GeneralsEnv(6, seed=3)
    obs, info = env.reset()
    for _ in range(25):   # armies to move: several legal actions per board
        obs, _, _, _, info = env.step(np.full((6, 2), env.pass_action))
    seats = np.array([[0], [1], [0], [1], [0], [1]])

    def actions(spec, torch_seed):
        torch.manual_seed(torch_seed)
        return evaluate.agent_factory(spec)(6, seats).act(env, obs, info["action_mask"])[:, 0].tolist()
    greedy = [actions(f"greedy:{bc}", s) for s in range(3)]
    sampled = [actions(str(bc), s) for s in range(3)]
    assert greedy[0] == greedy[1] == greedy[2] and not sampled[0] == sampled[1] == sampled[2]
    assert evaluate.agent_factory(f"greedy:{bc}")(2, 0).greedy and not evaluate.agent_factory(str(bc))(2, 0).greedy


def perturbed(value, by):
    """Every float of a JSON value moved by ``by`` (relative), as another CPU's kernels might."""
    if isinstance(value, dict):
        return {k: perturbed(v, by) for k, v in value.items()}
    if isinstance(value, list):
        return [perturbed(v, by) for v in value]
    return value * (1 + by) + by if isinstance(value, float) else value


def test_results_from_slightly_perturbed_inputs_leave_a_stored_file_unchanged(tmp_path):
    path = tmp_path / "results.json"
    # shaped as a run's results.json: nested sections, floats of every size and zero, ints, names, flags
    assert pipeline.write_json(path, {
        "agents": {"HASP": {"exploitability": 1.3877787807814457e-17, "games": 3000, "exact": True,
                            "winrate": {"R": 0.5000000000000001, "repeat": 0.6666666666666666, "c2": 0.0}},
                   "Self-Play seed 0": {"exploitability": 0.22183740139007568, "scored_against": "csp_5"}},
        "mixture": [0.19999998807907104, 0.0, 0.8000000119209289, 3.725290298461914e-09],
        "payoff": [[0.0, -0.3333333432674408], [0.3333333432674408, 0.0]],
        "reward": -1.0962500274181365, "samples": 1048576})
    committed = path.read_bytes()
    results = json.loads(committed)
    assert not pipeline.write_json(path, perturbed(results, 2.2e-7), pipeline.RESULTS_TOLERANCE)
    assert path.read_bytes() == committed            # byte for byte, on any CPU
    assert pipeline.write_json(path, perturbed(results, 1e-4), pipeline.RESULTS_TOLERANCE)
    assert path.read_bytes() != committed            # a real change is written
    assert pipeline.same_within({"a": [1, "x", True]}, {"a": [1, "x", True]}, 0.0)
    assert not pipeline.same_within({"a": [1.0]}, {"a": [1.0, 2.0]}, 1.0)
    assert not pipeline.same_within({"a": True}, {"a": 1}, 0.0)


def test_commands_say_what_they_reused_and_what_they_left_unchanged(tmp_path, capsys):
    run = pipeline.Run.open(pipeline.RPSConfig, "rps", {"run_dir": str(tmp_path / "r"), "quick": True})
    run.write_results("x", {"value": 1.0})
    assert run.report("results.json", "manifest.json") == f"wrote results.json; manifest.json unchanged in {run.dir}"
    run.stage("s", {"k": 1}, [], lambda: dict(files=["results.json"]))
    assert "s: made results.json in" in capsys.readouterr().out
    again = pipeline.Run.open(pipeline.RPSConfig, "rps", {"run_dir": str(tmp_path / "r"), "quick": True})
    again.stage("s", {"k": 1}, [], lambda: pytest.fail("an up-to-date stage must not be rebuilt"))
    assert "s: up to date (reused results.json)" in capsys.readouterr().out
    again.write_results("x", {"value": 1.0 + 1e-9})
    assert again.report("results.json", "manifest.json") == f"results.json, manifest.json unchanged in {again.dir}"


def _write_stages(run_dir: str, prefix: str, count: int) -> None:
    run = pipeline.Run.open(pipeline.RPSConfig, "rps", {"run_dir": run_dir, "quick": True})
    for i in range(count):
        run.stage(f"{prefix}{i}", {"i": i}, [], lambda: dict(files=[], seconds=0.0))
    run.set_members(**{prefix: [prefix]})
    run.write_results(prefix, {"done": count}, merge=True)


def test_two_commands_on_one_run_keep_each_others_records(tmp_path):
    """Two processes build stages of one run at once: every record, member and result of both is kept."""
    import multiprocessing
    run_dir = str(tmp_path / "r")
    pipeline.Run.open(pipeline.RPSConfig, "rps", {"run_dir": run_dir, "quick": True}).save()
    context = multiprocessing.get_context("fork")
    workers = [context.Process(target=_write_stages, args=(run_dir, prefix, 40)) for prefix in ("a", "b")]
    for w in workers:
        w.start()
    for w in workers:
        w.join(60)
    assert [w.exitcode for w in workers] == [0, 0]
    manifest = json.loads((tmp_path / "r" / "manifest.json").read_text())
    assert sorted(manifest["stages"]) == sorted(f"{p}{i}" for p in "ab" for i in range(40))
    assert manifest["members"] == {"a": ["a"], "b": ["b"]}
    assert json.loads((tmp_path / "r" / "results.json").read_text()) == {"a": {"done": 40}, "b": {"done": 40}}
    # a command opened before the other's stages existed sees them as up to date, and does not rebuild them
    late = pipeline.Run.open(pipeline.RPSConfig, "rps", {"run_dir": run_dir, "quick": True})
    _write_stages(run_dir, "c", 1)
    late.stage("c0", {"i": 0}, [], lambda: pytest.fail("a stage another command built must be reused"))


def test_tsne_embedding_is_stored_and_reused_until_its_inputs_change(tmp_path, monkeypatch):
    import plots
    rng = np.random.default_rng(0)
    points = rng.random((12, 5)).astype(np.float32)
    cache = tmp_path / "tsne.json"
    first = plots.tsne_embedding(cache, points, 3.0, 0)
    assert first.shape == (12, 2) and cache.is_file()
    stored = cache.read_bytes()

    class Refuse:
        def __init__(self, *args, **kwargs):
            raise AssertionError("t-SNE must not rerun on stored inputs")
    monkeypatch.setattr(plots, "TSNE", Refuse)
    np.testing.assert_array_equal(plots.tsne_embedding(cache, points, 3.0, 0), first)  # another CPU: same figure
    assert cache.read_bytes() == stored
    with pytest.raises(AssertionError, match="must not rerun"):
        plots.tsne_embedding(cache, points + 0.5, 3.0, 0)  # new inputs: computed anew


def test_each_script_helps_with_the_flags_it_reads(capsys):
    import csp
    import hasp
    import plots
    helps = {}
    for name, module in (("csp", csp), ("hasp", hasp), ("plots", plots)):
        assert module.main(["--game", "generals", "--help"]) == 0
        helps[name] = capsys.readouterr().out
    assert "--demo-games" in helps["csp"] and "--hasp-seeds" not in helps["csp"]
    assert "--hasp-seeds" in helps["hasp"] and "--demo-games" not in helps["hasp"]
    assert "--tsne-points" in helps["plots"] and "--iterations" not in helps["plots"]
    assert "--hasp-seeds" not in helps["plots"] and "--run-dir" in helps["plots"]
    seed_policy = helps["csp"][helps["csp"].index("--seed-policy"):].split("--heldout-from")[0]
    assert seed_policy.count("(default:") == 1
    assert plots.main(["--game", "generals", "--iterations", "5", "--help"]) == 0  # a hidden flag is still accepted
    capsys.readouterr()


def test_match_saves_every_game_as_a_replay_that_plays_back_to_its_result(tmp_path, capsys, monkeypatch):
    folder = tmp_path / "replays"
    assert evaluate.main(["match", "flobot", "random", "--games", "4", "--seed", "5", "--replays", str(folder),
                          "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    files = sorted(folder.glob("*.gioreplay"))
    assert [f.name for f in files] == [f"5_{g:04d}.gioreplay" for g in range(4)]
    wins = 0
    for g, file in enumerate(files):
        replay = replays.load_replay(file)
        seat_a = g % 2   # A plays seat 0 in even games
        assert replay.usernames[seat_a] == "flobot" and replay.usernames[1 - seat_a] == "random"
        result = replays.play_replay(replay, max_ticks=400)
        assert result["not_executed"] == []
        wins += result["winner"] == seat_a
    assert wins == out["wins"] > 0
    (tmp_path / "a_file").write_text("")
    played = []   # a folder that cannot be made is refused before the first game, naming the flag
    monkeypatch.setattr(evaluate, "play", lambda *a, **k: played.append(1))
    for bad in (tmp_path / "a_file", tmp_path / "a_file" / "below"):
        assert evaluate.main(["match", "flobot", "random", "--games", "2", "--replays", str(bad)]) == 1
        assert "--replays" in capsys.readouterr().err
    assert played == []


_REAL_STEP = generals_env.GeneralsEnv.step  # as imported: each patch below starts from it


def _interrupt_once_games_ended(monkeypatch, count: int) -> None:
    """Ctrl-C on the first tick after ``count`` games have ended, over all batches (GeneralsEnv.step raises it)."""
    ended = {}  # each env stepped: how many of its games have ended

    def step(env, actions):
        if sum(ended.values()) >= count:
            raise KeyboardInterrupt
        out = _REAL_STEP(env, actions)
        ended[env] = int((~out[-1]["active"]).sum())
        return out
    monkeypatch.setattr(generals_env.GeneralsEnv, "step", step)


def test_an_interrupted_match_reports_and_keeps_the_games_that_ended(tmp_path, capsys, monkeypatch):
    """FloBot against the idle player ends games 4 and 0 first (ticks 118 and 134 on seed 1's maps,
    then 1, 3, 2, 5): Ctrl-C after those prints their result, labelled as partial, keeps their
    replays, and exits 130."""
    _interrupt_once_games_ended(monkeypatch, 2)
    folder = tmp_path / "replays"
    args = ["match", "flobot", "idle", "--games", "6", "--seed", "1", "--replays", str(folder)]
    assert evaluate.main(args + ["--json"]) == 130
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["a", "b", "games", "wins", "draws", "losses", "score", "win_rate", "mean_reward",
                         "interrupted", "games_asked"]
    assert (out["games"], out["wins"], out["interrupted"], out["games_asked"]) == (2, 2, True, 6)
    assert sorted(f.name for f in folder.iterdir()) == ["1_0000.gioreplay", "1_0004.gioreplay"]
    _interrupt_once_games_ended(monkeypatch, 2)
    assert evaluate.main(args) == 130
    assert capsys.readouterr().out.startswith("interrupted after 2 of 6 games: flobot vs idle: score 100.0%")
    _interrupt_once_games_ended(monkeypatch, 3)  # the first batch's two games, and game 3 of the second
    with pytest.raises(evaluate.MatchInterrupted) as stop:
        evaluate.match("flobot", "idle", 6, seed=1, batch=2)
    assert (stop.value.result["games"], stop.value.games) == (3, 6)
    _interrupt_once_games_ended(monkeypatch, 0)  # before any game ended: no result, and it says so
    assert evaluate.main(args + ["--json"]) == 130
    assert json.loads(capsys.readouterr().out) == dict(a="flobot", b="idle", games=0, wins=0, draws=0, losses=0,
                                                       score=None, win_rate=None, mean_reward=None, interrupted=True,
                                                       games_asked=6)
    monkeypatch.undo()  # the saved games play back to FloBot's wins
    for file in folder.iterdir():
        seat_a = int(file.stem[-1]) % 2   # A plays seat 0 in even games
        assert replays.play_replay(replays.load_replay(file), max_ticks=400)["winner"] == seat_a


def test_table4_on_a_hand_built_case():
    """Two seeds of one method, two opponents: rewards averaged over seeds, win rates pooled over
    their games, and the min the mean over seeds of each seed's own worst opponent (not the worst
    of the means)."""
    def result(reward, wins, games=10):
        return dict(mean_reward=reward, wins=wins, games=games)
    evaluations = {"A seed 0": {"x": result(-0.2, 6), "y": result(-0.8, 2)},
                   "A seed 1": {"x": result(-0.6, 4), "y": result(0.0, 5)},
                   "B": {"x": result(0.5, 9), "y": result(-1.0, 0)}}
    table = evaluate.table4(evaluations, {"A": ["A seed 0", "A seed 1"], "B": ["B"]})
    assert table["A"]["x"]["reward"] == pytest.approx(-0.4) and table["A"]["x"]["reward_spread"] == pytest.approx(0.2)
    assert table["A"]["x"]["win_rate"] == pytest.approx(10 / 20) and table["A"]["y"]["win_rate"] == pytest.approx(7 / 20)
    assert table["A"]["x"]["games"] == 20 and table["A"]["x"]["games_per_agent"] == 10 and table["A"]["x"]["seeds"] == 2
    # seed 0's worst is y (-0.8), seed 1's is x (-0.6): min = -0.7, while the worst mean (y: -0.4) would be -0.4
    assert table["A"]["min"]["reward"] == pytest.approx(-0.7) and table["A"]["min"]["reward_spread"] == pytest.approx(0.1)
    assert table["B"]["min"]["reward"] == pytest.approx(-1.0)
    assert table["B"]["y"]["win_ci"] == pytest.approx([0.0, 0.2775], abs=1e-4)  # 0 of 10: Wilson's 95% interval
    assert table["A"]["x"]["win_ci"] == pytest.approx([0.2993, 0.7007], abs=1e-4)  # 10 of 20, pooled over seeds


def test_every_output_path_is_checked_before_the_work_starts(tmp_path, monkeypatch, capsys):
    """A folder given where a file goes, a file given where a folder goes, and a folder this user
    cannot write are each one line naming the flag, before any game is played or stage is built;
    a single game's line has no interval and a failed GIF write leaves no temp file."""
    import csp
    import plots
    played = []
    monkeypatch.setattr(evaluate, "play", lambda *a, **k: played.append(1))
    a_file = tmp_path / "notes.txt"
    a_file.write_text("x")
    cases = [(["match", "flobot", "random", "--games", "1", "--gif", str(tmp_path)], "that is a folder; name the file"),
             (["match", "flobot", "random", "--games", "1", "--seed", "-5"], "--seed must be at least 0, got -5"),
             (["imitation", "x.pt", "--games", "1", "--seed", "-1"], "--seed must be at least 0, got -1"),
             (["match", "flobot", "random", "--games", "1", "--replays", str(a_file / "r")], "is a file, not a folder")]
    for argv, words in cases:
        assert evaluate.main(argv) == 1
        assert words in capsys.readouterr().err
    assert csp.main(["--game", "generals", "--run-dir", str(a_file)]) == 1
    assert "--run-dir" in capsys.readouterr().err
    assert csp.main(["--game", "generals", "--run-dir", str(a_file / "new")]) == 1
    assert f"{a_file} is a file, not a folder" in capsys.readouterr().err
    read_only = tmp_path / "read_only"
    read_only.mkdir()
    (read_only / "manifest.json").write_text(json.dumps(dict(game="generals", config={}, stages={}, members={})))
    monkeypatch.setattr(pipeline.os, "access", lambda path, mode: Path(path) != read_only)  # root may write anywhere
    for main, argv in ((evaluate.main, ["match", "flobot", "random", "--games", "1", "--gif", str(read_only / "g.gif")]),
                       (csp.main, ["--game", "generals", "--run-dir", str(read_only / "new")]),
                       (plots.main, ["--game", "generals", "--run-dir", str(read_only)])):
        assert main(argv) == 1
        assert f"{read_only} is not writable" in capsys.readouterr().err
    assert played == [] and not list(tmp_path.glob("**/.*.tmp"))
    one = dict(games=1, wins=1, draws=0, losses=0, score=1.0, score_ci=float("nan"), mean_reward=0.5,
               reward_ci=float("nan"), mean_ticks=100.0)
    assert "nan" not in evaluate.describe(one) and "one game: no interval" in evaluate.describe(one)
    out, text = evaluate.match_report("a", "b", None, 10)
    assert out["games"] == 0 and out["wins"] == 0 and out["score"] is None and "no game had ended" in text


def test_a_run_checkpoint_that_differs_from_its_record_is_refused(tmp_path, capsys):
    """A checkpoint saved before checkpoints carried their weights' digest is checked against the
    SHA-256 its run's manifest recorded."""
    torch.manual_seed(0)
    nets.save_checkpoint(tmp_path / "csp_1.pt", nets.ConvPolicy(generals_env.N_CHANNELS, channels=4, n_head=0), {})
    stages = {"csp_1": dict(files={"csp_1.pt": "0" * 64})}
    (tmp_path / "manifest.json").write_text(json.dumps(dict(game="generals", config={}, stages=stages, members={})))
    assert evaluate.main(["match", str(tmp_path / "csp_1.pt"), "idle", "--games", "2"]) == 1
    assert "differs from the file its run recorded" in capsys.readouterr().err
    stages["csp_1"]["files"]["csp_1.pt"] = nets.file_digest(tmp_path / "csp_1.pt")
    (tmp_path / "manifest.json").write_text(json.dumps(dict(game="generals", config={}, stages=stages, members={})))
    assert evaluate.main(["match", str(tmp_path / "csp_1.pt"), "idle", "--games", "2"]) == 0


def test_an_evaluation_command_runs_on_one_thread_unless_told(monkeypatch):
    import numba
    threads, kernel_threads = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert evaluate.main(["match", "idle", "idle", "--games", "1", "--max-ticks", "5", "--json"]) == 0
        assert torch.get_num_threads() == 1 and numba.get_num_threads() == 1
        assert evaluate.main(["match", "idle", "idle", "--games", "1", "--threads", "0"]) == 1
    finally:
        torch.set_num_threads(threads)
        numba.set_num_threads(kernel_threads)


def test_the_progress_bar_ends_at_every_game(capsys):
    """A match's bar is drawn at its last game before it goes (a log of stderr kept 100/110)."""
    evaluate.match("idle", "idle", 5, seed=0, max_ticks=3, batch=2, progress=True, desc="five")
    assert "5/5" in capsys.readouterr().err
