"""Iterated RPS: the env, the scripted players, exact game theory and the Nash LP, against known answers."""
import itertools

import numpy as np
import pytest
import torch

import evaluate
import nets
import rps_env as R

UNIFORM = R.PolicyTable(np.full(3, 1 / 3), np.full((3, 3, 3), 1 / 3))


def random_table(rng, concentration=0.5):
    return R.PolicyTable(rng.dirichlet([concentration] * 3), rng.dirichlet([concentration] * 3, size=(3, 3)))


def test_env_rewards_observations_and_reset_for_every_pair_of_games():
    moves = np.array(list(itertools.product(range(3), repeat=4)))  # a1, b1, a2, b2
    env = R.RPSEnv(len(moves))
    obs, info = env.reset()
    assert obs.dtype == np.int16 and obs.shape == (81, 2, R.OBS_DIM)
    assert (obs[:, :, 0] == 1).all() and (obs[:, :, 1:] == 0).all()
    obs, reward, terminated, truncated, info = env.step(moves[:, [0, 1]])
    assert (reward == 0).all() and not terminated.any() and not truncated.any()
    assert (obs[:, :, 1] == 1).all()
    assert (obs[np.arange(81), 0, 2 + moves[:, 0]] == 1).all() and (obs[np.arange(81), 0, 5 + moves[:, 1]] == 1).all()
    assert (obs[np.arange(81), 1, 2 + moves[:, 1]] == 1).all() and (obs[np.arange(81), 1, 5 + moves[:, 0]] == 1).all()
    obs, reward, terminated, truncated, info = env.step(moves[:, [2, 3]])
    wins = (R.turn_outcome(moves[:, 0], moves[:, 1]) + R.turn_outcome(moves[:, 2], moves[:, 3]))
    np.testing.assert_array_equal(reward[:, 0], np.sign(wins))
    np.testing.assert_array_equal(reward[:, 1], -np.sign(wins))
    np.testing.assert_array_equal(info["winner"], np.where(wins > 0, 0, np.where(wins < 0, 1, -1)))
    assert terminated.all() and info["action_mask"].all() and info["action_mask"].shape == (81, 2, 3)
    assert (obs[:, :, 0] == 1).all() and (obs[:, :, 1:] == 0).all()  # next game's first observation
    np.testing.assert_array_equal(R.GAME_REWARD[tuple(moves.T)], np.sign(wins))


def test_env_rejects_bad_actions():
    env = R.RPSEnv(2)
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((2, 3), dtype=int))
    with pytest.raises(ValueError, match="rock"):
        env.step(np.array([[0, 3], [1, 1]]))
    with pytest.raises(ValueError, match="n_envs"):
        R.RPSEnv(0)


def test_scripted_players_match_their_definitions():
    assert R.beats(0) == 1 and R.beats(2) == 0 and R.turn_outcome(1, 0) == 1 and R.turn_outcome(0, 1) == -1
    for name in R.SCRIPTED_NAMES:
        t = R.scripted_table(name)
        assert np.allclose(t.turn1, 1 / 3) or t.turn1.max() == 1.0
    for k in range(1, 7):
        t = R.scripted_table(f"counter_{k}")
        for x, y in itertools.product(range(3), repeat=2):
            expected = (y + k) % 3 if k % 2 else (x + k) % 3
            assert t.turn2[x, y, expected] == 1.0
    same = lambda a, b: np.array_equal(a.turn1, b.turn1) and np.array_equal(a.turn2, b.turn2)  # noqa: E731
    assert same(R.scripted_table("counter_6"), R.scripted_table("repeat"))
    assert same(R.scripted_table("counter"), R.scripted_table("counter_1"))
    rock = R.scripted_table("rock_only")
    assert rock.turn1[0] == 1 and (rock.turn2[..., 0] == 1).all()
    with pytest.raises(ValueError, match="unknown scripted RPS player 'counter_7'"):
        R.scripted_table("counter_7")


def test_table_players_act_by_their_table_in_the_env():
    """counter_2 in seat 0 and repeat in seat 1, sampled in the env, follow the rules."""
    torch.manual_seed(0)
    env = R.RPSEnv(3000)
    obs, info = env.reset()
    players = [nets.PolicyAgent(nets.TablePolicy.of(R.scripted_table(n)), 3000, s)
               for s, n in enumerate(("counter_2", "repeat"))]

    def act(obs):
        full = np.zeros((3000, 2), dtype=np.int64)
        for p in players:
            p.place(p.act(env, obs, info["action_mask"]), full)
        return full
    first = act(obs)
    obs, *_ = env.step(first)
    second = act(obs)
    np.testing.assert_array_equal(second[:, 0], (first[:, 0] + 2) % 3)
    np.testing.assert_array_equal(second[:, 1], first[:, 1])
    assert np.abs(np.bincount(first[:, 0], minlength=3) / 3000 - 1 / 3).max() < 0.04


def test_exact_evaluation_agrees_with_sampling():
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    n = 20000
    for _ in range(3):
        a, b = random_table(rng), random_table(rng)
        env = R.RPSEnv(n)
        obs, info = env.reset()
        players = [nets.PolicyAgent(nets.TablePolicy.of(t), n, s) for s, t in enumerate((a, b))]
        for _turn in range(2):
            actions = np.concatenate([p.act(env, obs, info["action_mask"]) for p in players], axis=1)
            obs, reward, terminated, *_ = env.step(actions)
        assert terminated.all()
        sampled, exact = reward[:, 0].mean(), R.expected_reward(a, b)
        assert abs(sampled - exact) < 4 * reward[:, 0].std() / np.sqrt(n) + 1e-9
        score = (reward[:, 0] == 1).mean() + (reward[:, 0] == 0).mean() / 2
        assert abs(score - R.win_rate(a, b)) < 4 * 0.5 / np.sqrt(n)


def test_network_table_reads_a_network_that_plays_the_same_in_the_env():
    torch.manual_seed(0)
    net = nets.MLPPolicy(R.OBS_DIM, 3, hidden=16)
    for p in net.actor[-1].parameters():
        torch.nn.init.normal_(p, std=2.0)  # far from uniform, so a layout mix-up shows
    table = nets.network_table(net)
    env = R.RPSEnv(20000)
    obs, _ = env.reset()
    obs, *_ = env.step(np.random.default_rng(1).integers(0, 3, (20000, 2)))
    o = torch.as_tensor(obs[:, 0])
    actions = nets.PolicyAgent(net, 20000, 0).act(env, obs, np.ones((20000, 2, 3), dtype=bool))[:, 0]
    x, y = o[:, 2:5].argmax(1).numpy(), o[:, 5:8].argmax(1).numpy()
    for hx, hy in itertools.product(range(3), repeat=2):
        sel = (x == hx) & (y == hy)
        freq = np.bincount(actions[sel], minlength=3) / sel.sum()
        assert np.abs(freq - table.turn2[hx, hy]).max() < 4 * 0.5 / np.sqrt(sel.sum())
    t = R.scripted_table("counter_3")
    back = nets.network_table(nets.TablePolicy.of(t))
    assert np.allclose(back.turn1, t.turn1) and np.allclose(back.turn2, t.turn2, atol=1e-12)


def test_symmetric_policy_is_uniform_on_turn_one_and_equivariant():
    torch.manual_seed(0)
    net = nets.SymmetricPolicy(hidden=16)
    for p in net.mlp.actor[-1].parameters():
        torch.nn.init.normal_(p, std=2.0)
    table = nets.network_table(net)
    assert np.allclose(table.turn1, 1 / 3, atol=1e-6)
    for x, y, shift in itertools.product(range(3), range(3), range(3)):  # rotate every move by shift
        assert np.allclose(table.turn2[(x + shift) % 3, (y + shift) % 3], np.roll(table.turn2[x, y], shift),
                           atol=1e-6)


def test_best_response_and_exploitability_known_answers():
    assert abs(R.exploitability(UNIFORM)) < 1e-12
    assert R.exploitability(R.scripted_table("rock_only")) == pytest.approx(1.0)
    br, value = R.best_response(R.scripted_table("rock_only"))
    opening = int(br.turn1.argmax())  # rock (a draw, then win) and paper both reach reward 1
    assert opening in (0, 1) and (br.turn2[opening, 0] == [0, 1, 0]).all() and value == pytest.approx(1.0)
    # against repeat the best turn 2 is counter: win turn 2 always, so reward 2/3 (turn 1 is a coin toss)
    assert R.exploitability(R.scripted_table("repeat")) == pytest.approx(2 / 3)
    assert R.win_rate(R.scripted_table("counter_1"), R.scripted_table("repeat")) == pytest.approx(5 / 6)
    assert R.win_rate(UNIFORM, R.scripted_table("counter_4")) == pytest.approx(0.5)
    rng = np.random.default_rng(0)
    for _ in range(20):
        b = random_table(rng)
        br, value = R.best_response(b)
        assert R.expected_reward(br, b) == pytest.approx(value)
        assert all(R.expected_reward(random_table(rng), b) <= value + 1e-12 for _ in range(50))
        assert value >= -1e-12  # a symmetric zero-sum game has value 0
        assert R.expected_reward(b, br) == pytest.approx(-value)


def test_mixture_table_is_the_mixed_strategy():
    rng = np.random.default_rng(0)
    tables = [random_table(rng) for _ in range(4)] + [R.scripted_table("rock_only")]
    w = rng.dirichlet(np.ones(5))
    mix = R.mixture_table(tables, w)
    for _ in range(20):
        x = random_table(rng)
        mixed = sum(wi * R.expected_reward(t, x) for wi, t in zip(w, tables))
        assert R.expected_reward(mix, x) == pytest.approx(mixed, abs=1e-12)
    br, value = R.best_response(mix)
    assert value == pytest.approx(sum(wi * R.expected_reward(br, t) for wi, t in zip(w, tables)))
    # the six reasoning levels mixed uniformly are the equilibrium; the counters alone are not
    levels = [R.scripted_table(f"counter_{k}") for k in range(1, 7)]
    assert abs(R.exploitability(R.mixture_table(levels, np.full(6, 1 / 6)))) < 1e-12
    odd = R.mixture_table(levels, [1 / 3, 0, 1 / 3, 0, 1 / 3, 0])
    assert abs(R.exploitability(odd)) < 1e-12
    # a mixture of pure opening moves is NOT per-history uniform: the behavioural table keeps who played what
    openings = R.mixture_table([R.scripted_table(n) for n in ("rock_only", "paper_only", "scissors_only")],
                               np.full(3, 1 / 3))
    assert np.allclose(openings.turn1, 1 / 3) and openings.turn2[0, 2, 0] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="weights"):
        R.mixture_table(tables, [1.0])
    with pytest.raises(ValueError, match="turn2"):
        R.PolicyTable(np.full(3, 1 / 3), np.ones((3, 3, 3)))


def test_payoff_matrix_is_antisymmetric():
    rng = np.random.default_rng(2)
    payoff = R.payoff_matrix([random_table(rng) for _ in range(4)])
    np.testing.assert_allclose(payoff, -payoff.T, atol=1e-12)


def test_nash_lp_on_rps_and_biased_rps():
    rps = np.array([[0, -1, 1], [1, 0, -1], [-1, 1, 0]], dtype=float)
    x, value = evaluate.solve_nash(rps)
    np.testing.assert_allclose(x, 1 / 3, atol=1e-9)
    assert abs(value) < 1e-9
    # rock loses 5 to paper and beats scissors by 10; scissors beats paper by 1
    biased = np.array([[0, -5, 10], [5, 0, -1], [-10, 1, 0]], dtype=float)
    x, value = evaluate.solve_nash(biased)
    np.testing.assert_allclose(x, [1 / 16, 10 / 16, 5 / 16], atol=1e-9)
    assert abs(value) < 1e-9
    # a dominated strategy gets no weight; a non-square game has the right value
    x, value = evaluate.solve_nash(np.array([[1.0, 1.0], [0.0, 0.0]]))
    np.testing.assert_allclose(x, [1, 0], atol=1e-9)
    x, value = evaluate.solve_nash(np.array([[3.0, -1.0, 0.0], [-1.0, 1.0, 5.0]]))
    assert value == pytest.approx(1 / 3) and x == pytest.approx([1 / 3, 2 / 3])
    with pytest.raises(ValueError, match="finite"):
        evaluate.solve_nash(np.array([[np.nan]]))
