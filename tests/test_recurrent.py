"""The recurrent core (ConvPolicy(core="gru")): its memory through ticks, agents, PPO's replay,
cloning on game streams, HASP's bank, and the pipeline's --core flag."""
import json

import numpy as np
import pytest
import torch

import csp
import evaluate
import generals_env as ge
import hasp
import nets
import pipeline
import ppo


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def recurrent_net(in_channels: int, channels: int = 8, seed: int = 0) -> nets.ConvPolicy:
    """A GRU ConvPolicy whose memory already matters (its memory bias starts at zero otherwise)."""
    torch.manual_seed(seed)
    net = nets.ConvPolicy(in_channels, channels=channels, core="gru")
    torch.nn.init.normal_(net.memory_bias.weight, std=0.5)
    torch.nn.init.normal_(net.move_logits.weight, std=0.5)
    return net


def test_sequence_equals_tick_by_tick_steps_with_restarts():
    env = ge.GeneralsEnv(4, memory=True, seed=0)
    net = recurrent_net(env.n_channels)
    obs = [env.reset(seed=0)[0][:, 0]]
    for _ in range(5):
        obs.append(env.step(np.full((4, 2), env.pass_action))[0][:, 0])
    seq = torch.as_tensor(np.stack(obs))  # (6, 4, C, H, W)
    starts = torch.zeros(6, 4, dtype=torch.bool)
    starts[3, 1] = True  # game 1 restarts at tick 3
    logits, value, memory = net.sequence(seq, torch.zeros(4, 8), starts)
    step_memory, step_logits = None, []
    for t in range(6):
        if t == 3:
            step_memory[1] = 0.0
        out, _, step_memory = net.step(seq[t], step_memory)
        step_logits.append(out)
    torch.testing.assert_close(torch.stack(step_logits), logits)
    torch.testing.assert_close(step_memory, memory)
    # the memory is what makes tick 5 differ from a fresh start on the same board
    assert not torch.allclose(net.step(seq[5])[0], logits[5])
    with pytest.raises(ValueError, match="core='gru'.*step"):
        net(seq[0])
    with pytest.raises(ValueError, match="core one of"):
        nets.ConvPolicy(8, core="lstm")
    assert net.kwargs["core"] == "gru" and "core" not in nets.ConvPolicy(8).kwargs  # old checkpoints unchanged


def test_a_fresh_recurrent_network_plays_like_its_feedforward_twin():
    """The memory bias starts at zero: cloning starts from the feedforward network's function."""
    torch.manual_seed(3)
    net = nets.ConvPolicy(ge.N_MEMORY_CHANNELS, channels=8, core="gru")
    twin = nets.ConvPolicy(ge.N_MEMORY_CHANNELS, channels=8)
    twin.load_state_dict({k: v for k, v in net.state_dict().items() if not k.startswith(("core", "memory_bias"))})
    obs = torch.as_tensor(ge.GeneralsEnv(3, memory=True, seed=1).reset(seed=1)[0][:, 0])
    torch.testing.assert_close(net.step(obs)[0], twin(obs)[0])


def test_policy_agent_carries_each_games_memory_and_forgets_it_when_the_game_ends():
    env = ge.GeneralsEnv(3, memory=True, seed=2, autoreset=False, max_ticks=30)
    net = recurrent_net(env.n_channels)
    agent = nets.PolicyAgent(net, 3, 0, greedy=True)
    obs, info = env.reset()
    boards = []
    for _ in range(4):
        agent.act(env, obs, info["action_mask"], active=np.array([True, False, True]))
        boards.append(obs[:, 0].copy())
        obs, _, _, _, info = env.step(np.full((3, 2), env.pass_action))
    expected = net.sequence(torch.as_tensor(np.stack(boards)), torch.zeros(3, 8), torch.zeros(4, 3, dtype=torch.bool))[2]
    torch.testing.assert_close(agent.memory[[0, 2]], expected[[0, 2]])
    assert (agent.memory[1] == 0).all()  # never active: never stepped
    agent.games_ended(np.array([True, False, False]))
    assert (agent.memory[0] == 0).all() and (agent.memory[2] != 0).any()
    agent.reset()
    assert (agent.memory == 0).all()


def test_ppo_replays_the_rollouts_memory_exactly():
    """With lr 0 the update's replay of each game through the memory, restarts included (games
    of 12 ticks in rollouts of 16), gives back the rollout's log-probabilities: ratio 1."""
    env = ge.GeneralsEnv(4, memory=True, seed=0, max_ticks=12)
    net = recurrent_net(env.n_channels)
    cfg = ppo.PPOConfig(iterations=3, n_steps=16, update_epochs=2, lr=0.0, n_minibatches=2)
    history = ppo.train(env, net, cfg, learner_seats=(0, 1), progress=False)
    assert all(abs(row["approx_kl"]) < 1e-6 and row["clip_frac"] == 0 and row["games"] > 0 for row in history)
    assert ppo.train(env, net, ppo.PPOConfig(iterations=2, n_steps=8, update_epochs=1), progress=False,
                     opponents=[nets.PolicyAgent(recurrent_net(env.n_channels, seed=1), 4, 1)])[-1]["approx_kl"] > 0
    with pytest.raises(ValueError, match="4 games cannot fill 8 minibatches"):
        ppo.train(env, net, ppo.PPOConfig(iterations=1, n_steps=8, n_minibatches=8), progress=False,
                  opponents=[nets.PolicyAgent(recurrent_net(env.n_channels), 4, 1)])


def test_game_streams_lay_every_game_out_whole_and_in_order():
    sequences = torch.tensor([5, 7, 5, 9, 7, 5, 9, 9, 9, 2])  # interleaved like recorded ticks
    windows = ppo.game_streams(sequences, torch.arange(10), lanes=2, window=3, generator=torch.Generator().manual_seed(0))
    index = torch.cat([w[0] for w in windows])
    starts = torch.cat([w[1] for w in windows])
    assert sorted(index[index >= 0].tolist()) == list(range(10)) and all(len(w[0]) <= 3 for w in windows)
    for lane in range(2):
        games = []
        for i, s in zip(index[:, lane].tolist(), starts[:, lane].tolist()):
            if i < 0:
                continue
            if s:
                games.append([])
            games[-1].append(i)
            assert sequences[i].item() == sequences[games[-1][0]].item()  # a game starts only at a start
        for game in games:
            assert game == sorted(game)  # time order kept
            assert len(game) == int((sequences == sequences[game[0]]).sum())  # whole


@pytest.mark.slow
def test_imitate_learns_what_only_a_memory_can_know():
    """The expert's action at each tick is the bit shown one tick earlier, which the board no longer
    shows: a feedforward clone is left at chance, the recurrent clone learns it."""
    rng = np.random.default_rng(0)
    n_games, length, H, W = 120, 12, 2, 2
    bits = rng.integers(0, 2, size=(n_games, length))
    obs = torch.zeros(n_games, length, 1, H, W, dtype=torch.int16)
    obs[..., 0, 0, 0] = torch.as_tensor(bits)
    labels = np.concatenate([np.zeros((n_games, 1), dtype=np.int64), bits[:, :-1]], axis=1)  # 0 or 1: two moves
    n_actions = H * W * 8 + 1
    flat = dict(obs=obs.flatten(0, 1), mask=torch.ones(n_games * length, n_actions, dtype=torch.bool),
                actions=torch.as_tensor(labels).flatten(), sequences=torch.arange(n_games).repeat_interleave(length))
    scores = {}
    for core in ("none", "gru"):
        torch.manual_seed(0)
        net = nets.ConvPolicy(1, channels=8, n_shared=1, n_head=0, core=core)
        scores[core] = ppo.imitate(net, flat["obs"], flat["mask"], flat["actions"], sequences=flat["sequences"],
                                   epochs=60, batch_size=64, window=4, lr=3e-3, progress=False)["val_accuracy"]
    assert scores["none"] < 0.65 and scores["gru"] > 0.9, scores
    with pytest.raises(ValueError, match="recurrent network needs sequences"):
        ppo.imitate(nets.ConvPolicy(1, channels=8, core="gru"), flat["obs"], flat["mask"], flat["actions"], epochs=1)


def test_hasp_bank_keeps_a_recurrent_sub_policys_memory_while_another_plays():
    env = ge.GeneralsEnv(2, memory=True, seed=4, autoreset=False)
    rnn = recurrent_net(env.n_channels)
    bank = nets.SubPolicyBank([rnn, nets.ConvPolicy(env.n_channels, channels=8)])
    agent = nets.HASPAgent(None, bank, 2, 0, seed=0)
    obs, info = env.reset()
    boards = []
    for _ in range(5):
        agent.act(env, obs, info["action_mask"])
        boards.append(obs[:, 0].copy())
        obs, _, _, _, info = env.step(np.full((2, 2), env.pass_action))
    expected = rnn.sequence(torch.as_tensor(np.stack(boards)), torch.zeros(2, 8), torch.zeros(5, 2, dtype=torch.bool))[2]
    torch.testing.assert_close(agent.memories[0], expected)  # stepped every tick, chosen or not
    assert agent.memories[1] is None
    with pytest.raises(ValueError, match="needs memories and rows"):
        bank.act(obs[:, 0], info["action_mask"][:, 0], np.zeros(2, dtype=np.int64))
    meta_env = hasp.HASPEnv(ge.GeneralsEnv(2, memory=True, seed=4, max_ticks=3), bank)
    meta_env.reset(seed=4)
    for _ in range(3):
        meta_env.step(np.zeros((2, 2), dtype=np.int64))
    assert (meta_env.memories[0] == 0).all()  # the games ended at the cap: memories restarted


def test_pipeline_clones_and_trains_a_recurrent_policy(tmp_path):
    """--core gru through the warm start, one CSP generation and the imitation measure."""
    assert csp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(tmp_path),
                     "--observation", "memory", "--core", "gru", "--until", "csp_1"]) == 0
    net = nets.load_checkpoint(tmp_path / "csp_1.pt")[0]
    assert net.kwargs["core"] == "gru" and nets.memory_size(net) == net.kwargs["channels"]
    results = json.loads((tmp_path / "results.json").read_text())["csp"]
    assert 0 < results["bc"]["imitation"]["accuracy"] <= 1 and len(results["chain"]) == 1
    key = json.loads((tmp_path / "manifest.json").read_text())["stages"]["bc"]["key"]
    assert key["core"] == "gru"
    assert "core" not in pipeline.stage_key(pipeline.GeneralsConfig(), "bc")  # older runs stay up to date
    out = evaluate.imitation(str(tmp_path / "bc.pt"), games=2, seed=5, max_ticks=60)
    assert out["samples"] > 0 and 0 <= out["accuracy"] <= 1
