"""The shared PPO core: GAE, masking, learning, networks, cloning, checkpoints, CLI helpers, and the
training-speed benchmark (bench/ppo_speed.py)."""
import dataclasses
import fractions
import os
import time

import numpy as np
import pytest
import torch

import nets
from bench import ppo_speed
import options
import ppo
import rps_env

pytestmark = pytest.mark.usefixtures("one_thread")  # tiny nets: threads only add contention


def test_gae_matches_plain_loop():
    rng = np.random.default_rng(0)
    T, N, gamma, lam = 7, 5, 0.9, 0.8
    rewards, values = rng.normal(size=(T, N)), rng.normal(size=(T, N))
    ended, next_value = rng.random((T, N)) < 0.3, rng.normal(size=N)
    expected = np.zeros((T, N))
    for n in range(N):
        running = 0.0
        for t in reversed(range(T)):
            v_next = next_value[n] if t == T - 1 else values[t + 1, n]
            alive = 0.0 if ended[t, n] else 1.0
            delta = rewards[t, n] + gamma * v_next * alive - values[t, n]
            running = delta + gamma * lam * alive * running
            expected[t, n] = running
    adv, ret = ppo.gae(*(torch.tensor(a) for a in (rewards, values, ended, next_value)), gamma, lam)
    np.testing.assert_allclose(adv.numpy(), expected, rtol=1e-12)
    np.testing.assert_allclose(ret.numpy(), expected + values, rtol=1e-12)


def test_masking_never_samples_masked_and_entropy_stays_finite():
    torch.manual_seed(0)
    B, A = 4096, 7
    logits = torch.randn(B, A) * 5
    logits[:, 0] = 50.0  # the most likely action is masked out everywhere but row 0
    mask = torch.rand(B, A) < 0.4
    mask[torch.arange(B), torch.randint(1, A, (B,))] = True  # at least one legal action per row
    mask[1:, 0] = False
    mask[0] = False
    mask[0, 3] = True  # a row with a single legal action
    logits.requires_grad_(True)
    log_probs = nets.masked_log_probs(logits, mask)
    for _ in range(5):
        actions = nets.sample_actions(log_probs.detach())
        assert mask[torch.arange(B), actions].all()
    assert torch.isfinite(log_probs).all() and log_probs[~mask].max() < -1e7
    ent = nets.entropy(log_probs)
    assert torch.isfinite(ent).all() and abs(ent[0].item()) < 1e-6
    assert (ent <= torch.log(mask.sum(1).float()) + 1e-5).all()
    ent.sum().backward()
    assert torch.isfinite(logits.grad).all()


def test_sampling_follows_the_distribution():
    torch.manual_seed(1)
    probs = torch.tensor([0.1, 0.6, 0.3])
    actions = nets.sample_actions(probs.log().expand(40000, 3))
    freq = torch.bincount(actions, minlength=3).float() / 40000
    assert torch.allclose(freq, probs, atol=4 * (0.25 / 40000) ** 0.5)


def test_ppo_learns_to_beat_rock_only():
    torch.manual_seed(0)
    net = nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS)
    rock = nets.PolicyAgent(nets.TablePolicy.of(rps_env.scripted_table("rock_only")), 128, 1)
    cfg = ppo.PPOConfig(seed=0, iterations=30, n_steps=2, lr=3e-3)
    history = ppo.train(rps_env.RPSEnv(128), net, cfg, opponents=[rock], progress=False)
    assert rps_env.win_rate(nets.network_table(net), rps_env.scripted_table("rock_only")) > 0.95
    assert history[-1]["win_rate"] > 0.95 and history[0]["win_rate"] < 0.8
    assert [r["iteration"] for r in history] == list(range(1, 31))


def test_kl_divergence_known_values_and_masked_actions():
    p = torch.tensor([[0.5, 0.5, 0.0]])
    q = torch.tensor([[0.25, 0.75, 0.0]])
    mask = torch.tensor([[True, True, False]])
    kl = nets.kl_divergence(nets.masked_log_probs(p.log(), mask), nets.masked_log_probs(q.log(), mask))
    assert torch.allclose(kl, torch.tensor([0.5 * np.log(2) + 0.5 * np.log(2 / 3)], dtype=torch.float32), atol=1e-6)
    same = nets.masked_log_probs(torch.randn(4, 5), torch.ones(4, 5, dtype=torch.bool))
    assert torch.allclose(nets.kl_divergence(same, same), torch.zeros(4), atol=1e-6)


def test_kl_penalty_keeps_the_policy_near_its_reference():
    """Against rock-only, plain PPO learns paper; a strong KL penalty towards a uniform reference
    keeps the policy close to uniform."""
    def trained(kl_coef):
        torch.manual_seed(0)
        net = nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS)
        reference = nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS)
        for p in reference.parameters():
            torch.nn.init.zeros_(p)  # logits 0: uniform
        rock = nets.PolicyAgent(nets.TablePolicy.of(rps_env.scripted_table("rock_only")), 128, 1)
        cfg = ppo.PPOConfig(seed=0, iterations=30, n_steps=2, lr=3e-3, kl_coef=kl_coef)
        history = ppo.train(rps_env.RPSEnv(128), net, cfg, opponents=[rock], reference=reference, progress=False)
        return rps_env.win_rate(nets.network_table(net), rps_env.scripted_table("rock_only")), history
    free, free_history = trained(0.0)
    kept, kept_history = trained(10.0)
    assert free > 0.95 and kept < 0.75
    assert np.isnan(free_history[-1]["kl_reference"]) and kept_history[-1]["kl_reference"] < 0.1
    with pytest.raises(ValueError, match="reference"):
        ppo.train(rps_env.RPSEnv(4), nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS),
                  ppo.PPOConfig(iterations=1, kl_coef=0.1), learner_seats=(0, 1), progress=False)


def test_critic_warmup_fits_the_critic_and_leaves_the_policy_alone():
    def trained(iterations):
        torch.manual_seed(0)
        net = nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS)
        rock = nets.PolicyAgent(nets.TablePolicy.of(rps_env.scripted_table("rock_only")), 64, 1)
        ppo.train(rps_env.RPSEnv(64), net, ppo.PPOConfig(seed=0, iterations=iterations, n_steps=2, critic_warmup=2),
                  opponents=[rock], progress=False)
        return dict(net.named_parameters())
    torch.manual_seed(0)
    start = dict(nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS).named_parameters())
    warmed, later = trained(2), trained(3)
    for name in start:
        assert torch.equal(warmed[name], start[name]) == name.startswith("actor"), name
    assert not torch.equal(later["actor.0.weight"], start["actor.0.weight"])  # then the policy learns
    net = nets.MLPPolicy(2, 3)
    assert [id(p) for p in ppo.value_parameters(net)] == [id(p) for p in net.critic.parameters()]
    with pytest.raises(ValueError, match="value-only layers"):
        ppo.train(rps_env.RPSEnv(4), torch.nn.Linear(1, 1), ppo.PPOConfig(iterations=1, critic_warmup=1),
                  learner_seats=(0, 1), progress=False)


def test_an_annealed_entropy_bonus_falls_linearly_to_zero_in_the_loss_of_each_iteration(monkeypatch):
    cfg = ppo.PPOConfig(iterations=4, ent_coef=0.02, anneal_ent=True)
    assert [ppo.entropy_coef(cfg, i) for i in (1, 2, 3, 4)] == pytest.approx([0.02, 0.015, 0.01, 0.005])
    assert ppo.entropy_coef(ppo.PPOConfig(iterations=4, ent_coef=0.02), 3) == 0.02   # off: constant
    seen, original = [], ppo.ppo_loss

    def spy(net, cfg, *args):
        seen.append(cfg.ent_coef)
        return original(net, cfg, *args)
    monkeypatch.setattr(ppo, "ppo_loss", spy)
    rock = nets.PolicyAgent(nets.TablePolicy.of(rps_env.scripted_table("rock_only")), 8, 1)
    ppo.train(rps_env.RPSEnv(8), nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS),
              ppo.PPOConfig(seed=0, iterations=4, n_steps=2, n_minibatches=1, update_epochs=1, ent_coef=0.02,
                            anneal_ent=True), opponents=[rock], progress=False)
    assert seen == pytest.approx([0.02, 0.015, 0.01, 0.005])


def test_value_lr_scale_steps_the_critics_own_layers_at_that_multiple():
    def first_step(scale):  # one update of one minibatch: Adam's first step is lr * g / (|g| + eps)
        torch.manual_seed(0)
        net = nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS)
        start = {name: p.detach().clone() for name, p in net.named_parameters()}
        rock = nets.PolicyAgent(nets.TablePolicy.of(rps_env.scripted_table("rock_only")), 64, 1)
        cfg = ppo.PPOConfig(seed=0, iterations=1, n_steps=2, update_epochs=1, n_minibatches=1, value_lr_scale=scale)
        ppo.train(rps_env.RPSEnv(64), net, cfg, opponents=[rock], progress=False)
        return {name: p.detach() - start[name] for name, p in net.named_parameters()}
    base, triple = first_step(1.0), first_step(3.0)
    for name in base:
        assert base[name].abs().max() > 0, name
        if name.startswith("critic"):
            # to fp32 rounding of weights near 1 (the steps are about 2.5e-4 and 7.5e-4)
            torch.testing.assert_close(triple[name], 3.0 * base[name], rtol=0, atol=5e-7)
        else:
            assert torch.equal(triple[name], base[name]), name
    with pytest.raises(ValueError, match="value-only layers"):
        ppo.train(rps_env.RPSEnv(4), torch.nn.Linear(1, 1), ppo.PPOConfig(iterations=1, value_lr_scale=2.0),
                  learner_seats=(0, 1), progress=False)


def test_training_is_reproducible_and_logs_csv(tmp_path):
    def run():
        torch.manual_seed(3)
        net = nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS, hidden=16)
        cfg = ppo.PPOConfig(seed=3, iterations=3, n_steps=4, target_kl=0.5)
        ppo.train(rps_env.RPSEnv(8), net, cfg, learner_seats=(0, 1), log_path=tmp_path / "log.csv",
                  progress=False)
        return torch.cat([p.flatten() for p in net.parameters()])
    assert torch.equal(run(), run())
    lines = (tmp_path / "log.csv").read_text().splitlines()
    assert len(lines) == 4 and "approx_kl" in lines[0] and "win_rate" in lines[0]


def test_train_rejects_seats_that_do_not_cover_the_game():
    net = nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS)
    with pytest.raises(ValueError, match="seat"):
        ppo.train(rps_env.RPSEnv(4), net, ppo.PPOConfig(iterations=1), learner_seats=(0,), progress=False)
    both = nets.PolicyAgent(net, 4, np.array([[0], [1], [0], [1]]))  # seats alternate: not a fixed opponent seat
    with pytest.raises(ValueError, match="seat"):
        ppo.train(rps_env.RPSEnv(4), net, ppo.PPOConfig(iterations=1), opponents=[both], progress=False)


class RecordingEnv(rps_env.RPSEnv):
    def step(self, actions):
        self.last_actions = np.asarray(actions)
        return super().step(actions)


def test_reward_fn_changes_what_is_learned():
    """A shaping hook paying 2 per scissors move must beat the true reward's pull to paper."""
    torch.manual_seed(0)
    net = nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS)
    rock = nets.PolicyAgent(nets.TablePolicy.of(rps_env.scripted_table("rock_only")), 128, 1)
    history = ppo.train(RecordingEnv(128), net, ppo.PPOConfig(seed=0, iterations=30, n_steps=2, lr=3e-3),
                        opponents=[rock], reward_fn=lambda env, reward, *_: reward + 2.0 * (env.last_actions == 2),
                        progress=False)
    assert nets.network_table(net).turn1[2] > 0.9
    assert history[-1]["mean_return"] < 0.5  # metrics keep the true reward: scissors draws or loses to rock


class Constant(ppo.Agent):
    """Always the same move; counts the games it was asked to act in."""

    def __init__(self, move, n_envs, seats):
        super().__init__(n_envs, seats)
        self.move, self.asked = move, 0

    def act(self, env, obs, action_mask, active=None):
        self.asked += self.n_envs if active is None else int(np.sum(active))
        return np.full((self.n_envs, self.k), self.move)


def test_pool_agent_keeps_one_member_per_game():
    members = [Constant(m, 3000, 1) for m in range(3)]
    pool = nets.PoolAgent(members, [0.2, 0.5, 0.3], 3000, 1, seed=0)
    obs, mask = np.zeros((3000, 2, 8)), np.ones((3000, 2, 3), dtype=bool)
    first = pool.act(None, obs, mask)[:, 0]
    assert (first == pool.act(None, obs, mask)[:, 0]).all()  # same member while the game runs
    assert sum(m.asked for m in members) == 2 * 3000          # each member acts only in its own games
    assert np.abs(np.bincount(first, minlength=3) / 3000 - [0.2, 0.5, 0.3]).max() < 0.04
    ended = np.zeros(3000, dtype=bool)
    ended[:1500] = True
    pool.games_ended(ended)
    second = pool.act(None, obs, mask)[:, 0]
    assert (second[1500:] == first[1500:]).all() and not (second[:1500] == first[:1500]).all()
    full = pool.place(pool.act(None, obs, mask), np.full((3000, 2), -1))
    assert (full[:, 1] == second).all() and (full[:, 0] == -1).all()
    with pytest.raises(ValueError, match="weight"):
        nets.PoolAgent([Constant(0, 2, 1)], [0.5], 2, 1)


def test_policy_agent_acts_only_in_active_games_and_its_own_seat():
    net = nets.TablePolicy.of(rps_env.scripted_table("paper_only"))
    agent = nets.PolicyAgent(net, 4, np.array([[0], [1], [1], [0]]))
    env = rps_env.RPSEnv(4)
    obs, info = env.reset()
    active = np.array([True, True, False, True])
    actions = agent.act(env, obs, info["action_mask"], active)
    assert actions[:, 0].tolist() == [1, 1, 2, 1]  # paper where active, the last index elsewhere
    full = agent.place(actions, np.full((4, 2), -1))
    assert full.tolist() == [[1, -1], [-1, 1], [-1, 2], [1, -1]]
    with pytest.raises(ValueError, match="one seat"):
        nets.PolicyAgent(net, 4, (0, 1)).act(env, obs, info["action_mask"])


@pytest.mark.parametrize("height,width", [(12, 12), (7, 9)])
def test_conv_policy_shapes_and_action_index(height, width):
    torch.manual_seed(0)
    net = nets.ConvPolicy(in_channels=5, channels=8)
    obs = torch.randint(0, 3000, (3, 5, height, width), dtype=torch.int16)
    logits, value = net(obs)
    assert logits.shape == (3, height * width * 8 + 1) and value.shape == (3,)
    # index ((row*w + col)*4 + direction)*2 + half must read channel direction*2 + half at (row, col)
    h = net.policy_trunk(net.shared(torch.log1p(obs.float())))
    cells = net.move_logits(h)
    row, col, direction, half = 2, 5, 3, 1
    index = ((row * width + col) * 4 + direction) * 2 + half
    assert torch.allclose(logits[:, index], cells[:, direction * 2 + half, row, col])
    assert torch.allclose(logits[:, -1], net.pass_logit(h.mean(dim=(2, 3))).squeeze(-1))
    assert len(list(net.shared.children())) == 2 * 3  # the paper's 3 shared conv layers


def test_imitate_clones_counter():
    torch.manual_seed(0)
    env = rps_env.RPSEnv(2000)
    obs, _ = env.reset()
    obs, *_ = env.step(np.random.default_rng(0).integers(0, 3, (2000, 2)))  # every turn-2 history
    expert = nets.PolicyAgent(nets.TablePolicy.of(rps_env.scripted_table("counter_1")), 2000, 0)
    seat_obs = torch.as_tensor(obs[:, 0])
    mask = torch.ones(2000, 3, dtype=torch.bool)
    actions = torch.as_tensor(expert.act(None, obs, np.ones((2000, 2, 3), dtype=bool))[:, 0])
    net = nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS, hidden=32)
    metrics = ppo.imitate(net, seat_obs, mask, actions, epochs=15, batch_size=128, lr=3e-3, progress=False)
    assert metrics["val_accuracy"] > 0.99 and metrics["train_loss"] < 0.1
    learned = nets.network_table(net).turn2.argmax(-1)
    assert (learned == rps_env.scripted_table("counter_1").turn2.argmax(-1)).all()
    with pytest.raises(ValueError, match="illegal"):
        ppo.imitate(net, seat_obs, torch.zeros_like(mask), actions, progress=False)


def test_imitate_fits_value_targets():
    """The value head learns a known function of the observation (the own turn-1 move)."""
    torch.manual_seed(0)
    env = rps_env.RPSEnv(3000)
    env.reset()
    obs, *_ = env.step(np.random.default_rng(0).integers(0, 3, (3000, 2)))
    seat_obs = torch.as_tensor(obs[:, 0])
    targets = seat_obs[:, 2:5].argmax(1).float() - 1.0       # -1, 0, +1 for rock, paper, scissors
    mask = torch.ones(3000, 3, dtype=torch.bool)
    actions = torch.zeros(3000, dtype=torch.long)
    net = nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS, hidden=32)
    metrics = ppo.imitate(net, seat_obs, mask, actions, value_targets=targets, epochs=20, lr=3e-3,
                          progress=False)
    assert metrics["val_value_mse"] < 0.01
    with pytest.raises(ValueError, match="value_targets"):
        ppo.imitate(net, seat_obs, mask, actions, value_targets=targets[:10], progress=False)


def test_cloned_conv_policy_critic_starts_at_an_even_game():
    """Cloning without value targets leaves the critic at exactly 0 on every state (PPO then
    starts from unbiased advantages); with value targets the same head learns."""
    torch.manual_seed(0)
    obs = torch.randint(0, 50, (256, 5, 6, 6), dtype=torch.int16)
    n_actions = 6 * 6 * 8 + 1
    mask = torch.ones(256, n_actions, dtype=torch.bool)
    actions = torch.randint(0, n_actions, (256,))
    net = nets.ConvPolicy(5, channels=8, n_head=1)
    ppo.imitate(net, obs, mask, actions, epochs=3, val_fraction=0.0, progress=False)
    with torch.no_grad():
        assert net(obs)[1].abs().max().item() == 0.0
    ppo.imitate(net, obs, mask, actions, value_targets=torch.full((256,), -0.5), vf_coef=1.0, epochs=30,
                batch_size=64, lr=3e-3, val_fraction=0.0, progress=False)
    with torch.no_grad():
        assert abs(net(obs)[1].mean().item() + 0.5) < 0.1


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    networks = [nets.MLPPolicy(rps_env.OBS_DIM, 3, hidden=16), nets.ConvPolicy(4, channels=8, n_head=2),
                nets.SymmetricPolicy(hidden=8), nets.TablePolicy.of(rps_env.scripted_table("counter_2"))]
    metadata = {"config": {"lr": 0.1, "name": "x"}, "seed": 3, "iterations": 7, "metrics": {"win_rate": 0.9}}
    for net in networks:
        path = tmp_path / f"{type(net).__name__}.pt"
        nets.save_checkpoint(path, net, metadata)
        loaded, meta = nets.load_checkpoint(path, expected_class=type(net).__name__)
        assert type(loaded) is type(net) and meta == metadata
        obs = torch.randint(0, 2, (2, 4, 5, 6) if isinstance(net, nets.ConvPolicy) else (2, rps_env.OBS_DIM),
                            dtype=torch.int16)
        for a, b in zip(net(obs), loaded(obs)):
            assert torch.equal(a, b)
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temp files


def test_checkpoint_errors_name_file_and_problem(tmp_path):
    net = nets.MLPPolicy(rps_env.OBS_DIM, 3, hidden=16)
    good = tmp_path / "good.pt"
    nets.save_checkpoint(good, net, {})
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        nets.load_checkpoint(tmp_path / "missing.pt")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(good.read_bytes()[:100])
    with pytest.raises(nets.CheckpointError, match="corrupt.pt.*corrupt"):
        nets.load_checkpoint(corrupt)
    # a pickle that would run code is refused, and the message does not advise loading it unsafely
    foreign = tmp_path / "foreign.pt"
    torch.save({"format_version": nets.CHECKPOINT_FORMAT, "payload": fractions.Fraction(1, 3)}, foreign)
    with pytest.raises(nets.CheckpointError, match="foreign.pt is corrupt or not a checkpoint") as refused:
        nets.load_checkpoint(foreign)
    assert "weights_only" not in str(refused.value)
    # torch's current message form for a pickle that calls os.system: its reason is kept, its advice dropped
    class RunsCode:
        def __reduce__(self):
            return (os.system, ("true",))
    evil = tmp_path / "evil.pt"
    torch.save({"format_version": nets.CHECKPOINT_FORMAT, "payload": RunsCode()}, evil)
    with pytest.raises(nets.CheckpointError, match="evil.pt is corrupt or not a checkpoint") as refused:
        nets.load_checkpoint(evil)
    assert "GLOBAL posix.system" in str(refused.value) or "GLOBAL nt.system" in str(refused.value)
    assert "weights_only" not in str(refused.value) and "arbitrary code" not in str(refused.value)
    with pytest.raises(nets.CheckpointError, match="good.pt holds a MLPPolicy, expected a ConvPolicy"):
        nets.load_checkpoint(good, expected_class="ConvPolicy")

    def saved_with(path, **changes):
        checkpoint = torch.load(good, weights_only=True)
        checkpoint.update(changes)
        torch.save(checkpoint, path)
        return path
    with pytest.raises(nets.CheckpointError, match="old.pt has format version 0"):
        nets.load_checkpoint(saved_with(tmp_path / "old.pt", format_version=0))
    with pytest.raises(nets.CheckpointError, match="unknown network class 'Nope'"):
        nets.load_checkpoint(saved_with(tmp_path / "unknown.pt", network_class="Nope"))
    with pytest.raises(nets.CheckpointError, match="wide.pt does not fit MLPPolicy"):
        nets.load_checkpoint(saved_with(tmp_path / "wide.pt", network_kwargs=dict(net.kwargs, hidden=32)))


@dataclasses.dataclass
class _Flags:
    lr: float = dataclasses.field(default=0.1, metadata={"help": "rate"})
    anneal: bool = True
    kl: "float | None" = None
    mode: str = dataclasses.field(default="a", metadata={"choices": ["a", "b"]})


def test_config_flags_from_dataclass(capsys):
    cfg = options.parse_config(_Flags, ["--lr", "0.5", "--no-anneal", "--kl", "0.02", "--mode", "b"])
    assert cfg == _Flags(lr=0.5, anneal=False, kl=0.02, mode="b")
    assert options.parse_config(_Flags, []) == _Flags()
    for bad in (["--lr", "fast"], ["--mode", "c"], ["--nope"]):
        with pytest.raises(SystemExit):
            options.parse_config(_Flags, bad)
        assert "error:" in capsys.readouterr().err


def test_config_parser_only_given_keeps_just_the_flags_on_the_command_line(capsys):
    parser = options.config_parser(_Flags, "d", only_given=True)
    assert vars(parser.parse_args(["--no-anneal"])) == {"anneal": False}
    parser.print_help()
    assert "rate (default: 0.1)" in capsys.readouterr().out


def test_check_device_names_the_problem():
    assert nets.check_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="--device 'foo' is not a torch device"):
        nets.check_device("foo")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="--device cuda: CUDA is not available"):
            nets.check_device("cuda")


def test_stale_temp_files_are_removed_and_a_write_in_progress_is_not(tmp_path):
    (tmp_path / "logs").mkdir()
    for stale in (tmp_path / ".csp_1.pt.abc.tmp", tmp_path / "logs" / ".csp_1.csv.x.tmp"):
        stale.write_bytes(b"half")
        os.utime(stale, (time.time() - 600, time.time() - 600))  # left by a command killed 10 minutes ago
    (tmp_path / ".csp_2.pt.def.tmp").write_bytes(b"being written")  # another command's write, right now
    (tmp_path / "csp_1.pt").write_bytes(b"whole")
    assert len(nets.remove_stale_temp_files(tmp_path)) == 2
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == [".csp_2.pt.def.tmp", "csp_1.pt"]


def test_bf16_autocast_keeps_the_networks_outputs_close_and_float32():
    torch.manual_seed(0)
    net = nets.ConvPolicy(5, channels=16, n_head=1)
    obs = torch.randint(0, 60, (32, 5, 8, 8), dtype=torch.int16)
    with torch.no_grad():
        exact = net(obs)
        with nets.autocast("bf16", "cpu"):
            fast = net(obs)
    for a, b in zip(exact, fast):
        assert b.dtype == torch.float32 and torch.allclose(a, b, atol=0.05)


def test_bf16_falls_back_to_fp32_with_a_notice_without_native_units(monkeypatch, capsys):
    monkeypatch.setattr(nets, "bf16_is_native", lambda device: False)
    assert nets.resolve_precision("bf16", "cpu") == "fp32"
    assert capsys.readouterr().err.count("\n") == 1
    assert nets.resolve_precision("fp32", "cpu") == "fp32"
    with pytest.raises(ValueError, match="--precision must be one of auto, fp32, bf16"):
        nets.resolve_precision("fp16", "cpu")


def test_ppo_trains_under_bf16():
    torch.manual_seed(0)
    net = nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS)
    rock = nets.PolicyAgent(nets.TablePolicy.of(rps_env.scripted_table("rock_only")), 128, 1, precision="bf16")
    cfg = ppo.PPOConfig(seed=0, iterations=30, n_steps=2, lr=3e-3, precision="bf16")
    history = ppo.train(rps_env.RPSEnv(128), net, cfg, opponents=[rock], progress=False)
    assert history[-1]["win_rate"] > 0.9


def test_board_trunk_sees_the_whole_board_and_the_plain_one_does_not(tmp_path):
    torch.manual_seed(0)
    for trunk, seen in (("plain", 0.25), ("unet", 1.0), ("board", 1.0)):   # the corner cell's move logit
        net = nets.ConvPolicy(6, channels=8, n_shared=3, n_head=2, trunk=trunk)
        obs = (torch.rand(1, 6, 12, 12) * 5).requires_grad_(True)
        net(obs)[0][0, 0].backward()
        assert (obs.grad.abs().sum(1) > 0).float().mean().item() == seen
        assert net(torch.rand(2, 6, 17, 19) * 5)[0].shape == (2, 17 * 19 * 8 + 1)  # any board size
    nets.save_checkpoint(tmp_path / "board.pt", net, {})
    loaded = nets.load_checkpoint(tmp_path / "board.pt", expected_class="ConvPolicy")[0]
    assert loaded.kwargs["trunk"] == "board" and torch.equal(loaded(obs.detach())[0], net(obs.detach())[0])
    assert "trunk" not in nets.ConvPolicy(6, channels=8).kwargs  # plain checkpoints keep their kwargs


def test_imitate_holds_out_whole_groups_and_stops_early():
    torch.manual_seed(0)
    obs = torch.randn(600, rps_env.OBS_DIM)
    mask, actions = torch.ones(600, 3, dtype=torch.bool), torch.randint(0, 3, (600,))
    groups = torch.arange(600) // 60  # ten "games" of 60 samples
    net = nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS, hidden=8)
    # lr 0: the held-out loss never improves after the first epoch, so patience 2 stops at epoch 4
    metrics = ppo.imitate(net, obs, mask, actions, epochs=20, lr=0.0, groups=groups, val_fraction=0.2, patience=2,
                          progress=False)
    assert (metrics["epochs"], metrics["best_epoch"]) == (4, 1)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    metrics = ppo.imitate(net, obs, mask, actions, epochs=30, lr=3e-2, groups=groups, val_fraction=0.2, patience=1,
                          progress=False)
    assert metrics["epochs"] < 30 and metrics["best_epoch"] <= metrics["epochs"]  # random labels: it overfits
    assert any(not torch.equal(before[k], v) for k, v in net.state_dict().items())


def test_flops_per_sample_counts_every_layer_by_hand():
    net = nets.ConvPolicy(5, channels=4, n_shared=1, n_head=0)
    H, W = 3, 4
    cells = H * W
    expected = 2 * (cells * 4 * 5 * 9        # the shared 3x3 conv: 4 outputs per cell, 5 x 9 inputs each
                    + cells * 8 * 4          # move logits, 1x1: 8 per cell from 4
                    + 1 * 4                  # pass logit from 4 pooled features
                    + 4 * 8 + 1 * 4)         # value head: 8 pooled -> 4 -> 1
    assert ppo_speed.flops_per_sample(net, torch.zeros(2, 5, H, W)) == expected


@pytest.mark.parametrize("trunk", ["plain", "board", "unet"])
def test_flops_per_sample_agrees_with_torchs_flop_counter(trunk):
    """torch's own count of the matmul and convolution FLOPs of the same forward pass, an independent
    reference (it counts 2 per multiply-add, as flops_per_sample does)."""
    from torch.utils.flop_counter import FlopCounterMode
    net, obs = nets.ConvPolicy(5, channels=8, n_shared=2, n_head=1, trunk=trunk), torch.zeros(3, 5, 12, 12)
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        nets.policy_step(net, obs)
    assert ppo_speed.flops_per_sample(net, obs) == pytest.approx(counter.get_total_flops() / len(obs))


def test_bench_times_the_network_it_is_asked_for():
    """`bench/ppo_speed.py --channels/--n-head` time that network: its FLOPs per sample are those of
    ConvPolicy(18 planes, c channels, 3 shared layers, h head layers) on 12x12, counted by hand in
    multiply-adds per board (x 2 for FLOPs): the shared 3x3 convs 144 c (18 + 2c) 9, the two heads'
    2h x 144 c c 9, the 1x1 move logits 144 x 8c, the pass logit c, the value head 2c c + c. A sample
    costs one rollout forward pass and 4 update epochs of forward and backward (3 passes): 13 in all."""
    results = {(c, h): ppo_speed.bench(ppo_speed.BenchConfig(n_envs=2, n_steps=2, iterations=1, channels=c, n_head=h))
               for c, h in ((16, 1), (32, 1), (32, 2))}
    forward = {(16, 1): 2 * 1_719_328, (32, 1): 2 * 6_093_888, (32, 2): 2 * 8_748_096}
    for key, result in results.items():
        assert result["flops_per_sample"] == pytest.approx(13 * forward[key])
        assert result["end_to_end_samples_per_s"] > 0 and result["batch"] == 8


def test_a_checkpoint_whose_weights_were_corrupted_is_refused(tmp_path):
    """200 bytes flipped inside a tensor: the file still unzips and torch loads it, but its weights
    no longer hash to the digest it was saved with."""
    torch.manual_seed(0)
    net = nets.ConvPolicy(4, channels=16, n_head=1)
    path = tmp_path / "net.pt"
    nets.save_checkpoint(path, net, {})
    data = bytearray(path.read_bytes())
    weights = max(net.state_dict().values(), key=lambda t: t.numel()).numpy().tobytes()
    start = data.find(weights[:64])
    assert start > 0
    data[start + 100:start + 300] = bytes(b ^ 0xFF for b in data[start + 100:start + 300])
    path.write_bytes(bytes(data))
    torch.load(path, weights_only=True)   # what went unnoticed before
    with pytest.raises(nets.CheckpointError, match="corrupt: its weights do not hash"):
        nets.load_checkpoint(path)
