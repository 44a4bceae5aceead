"""Cross-check of ppo.train against a trusted implementation: sb3-contrib's MaskablePPO.

    pip install -r requirements.txt -r bench/requirements.txt
    python bench/maskable_ppo.py --run-dir runs/learner/sb3_e1mb8_s0 --ppo-seed 0

The same learner benchmark as ``python learner.py`` (its flags, its files, its scores): PPO from
the committed FloBot clone, trained directly against FloBot with the same reward (the paper's,
plus the potential-based shaping), the same network (the clone's ConvPolicy is MaskablePPO's actor
and critic), the same rollout (32 games x 64 ticks), epochs, minibatches, learning rate, clipping,
entropy and value weights, and scored against FloBot on the same evaluation maps at the same
milestones, into a learner.json that ``plots.py ablation`` reads beside ppo.train's runs. The
environment is the project's Gymnasium wrapper (``gym_env.GeneralsGymEnv``), one game per
copy, in stable-baselines3's DummyVecEnv. What differs is MaskablePPO's own: its value loss is
unclipped (``clip_range_vf=None``, its default) where ppo.train clips it, and it steps the games
one by one where ppo.train steps the batch at once, and it trains in fp32 (its scoring games use
--precision, as ppo.train's do).
"""
from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import evaluate  # noqa: E402
import flobot  # noqa: E402
import generals_env  # noqa: E402
import gym_env  # noqa: E402
import learner  # noqa: E402
import nets  # noqa: E402
import options  # noqa: E402
import pipeline  # noqa: E402
import rewards  # noqa: E402

try:
    from sb3_contrib import MaskablePPO
    from sb3_contrib.common.maskable.policies import MaskableActorCriticPolicy
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv
except ImportError:
    MaskablePPO = None


class FloBotGame(gym_env.GeneralsGymEnv):
    """One game against FloBot in seat 1, memory planes on, trained on the learner benchmark's reward;
    the tick cap ends the game as a draw (terminal, as in ppo.train: nothing is bootstrapped past it)."""

    def __init__(self, cfg: learner.LearnerConfig):
        super().__init__(max_ticks=cfg.max_ticks, memory=True)
        self.cfg = cfg

    def reset(self, *, seed=None, options=None):
        out = super().reset(seed=seed, options=options)
        self.flobot = flobot.FloBotAgent(1, 1)
        self.reward_fn = rewards.GeneralsReward(self.cfg.step_penalty, shaping=self.cfg.shaping, gamma=self.cfg.gamma)
        return out

    def step(self, action):
        obs, info = self._last
        theirs = int(self.flobot.act(self.env, obs, info["action_mask"])[0, 0])
        obs, reward, terminated, truncated, info = self.env.step(np.array([[int(action), theirs]]))
        self._last = (obs, info)
        shaped = self.reward_fn(self.env, reward, terminated, truncated, info)
        return (obs[0, 0], float(shaped[0, 0]), bool(terminated[0] or truncated[0]), False,
                {"action_mask": info["action_mask"][0, 0], "winner": int(info["winner"][0])})


def clone_policy_class(start: str):
    """A MaskableActorCriticPolicy whose actor and critic are the ConvPolicy saved at ``start``."""

    class ClonePolicy(MaskableActorCriticPolicy):
        def _build(self, lr_schedule) -> None:
            self.net = nets.load_checkpoint(start, expected_class="ConvPolicy")[0]
            self.optimizer = self.optimizer_class(self.net.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

        def _distribution(self, obs, action_masks):
            logits, value = self.net(obs)
            dist = self.action_dist.proba_distribution(action_logits=logits)
            if action_masks is not None:
                dist.apply_masking(action_masks)
            return dist, value[:, None]

        def forward(self, obs, deterministic=False, action_masks=None):
            dist, value = self._distribution(obs, action_masks)
            actions = dist.get_actions(deterministic=deterministic)
            return actions, value, dist.log_prob(actions)

        def evaluate_actions(self, obs, actions, action_masks=None):
            dist, value = self._distribution(obs, action_masks)
            return value, dist.log_prob(actions), dist.entropy()

        def get_distribution(self, obs, action_masks=None):
            return self._distribution(obs, action_masks)[0]

        def predict_values(self, obs):
            return self.net(obs)[1][:, None]

    return ClonePolicy


def main(argv=None) -> int:
    if MaskablePPO is None:
        print("error: this cross-check needs sb3-contrib: pip install -r bench/requirements.txt", file=sys.stderr)
        return 1
    cfg = options.parse_config(learner.LearnerConfig, argv, "The learner benchmark with sb3-contrib's MaskablePPO.")
    if (cfg.kl_coef or cfg.critic_warmup or cfg.adv_keep < 1 or cfg.ema_decay or cfg.lr_warmup or cfg.norm_returns
            or cfg.stop_samples):
        print("error: the cross-check runs none of ppo.train's own levers (--kl-coef, --critic-warmup, --adv-keep, "
              "--ema-decay, --lr-warmup, --norm-returns) and trains to --samples (no --stop-samples)", file=sys.stderr)
        return 1
    try:
        pipeline.validate(cfg)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    generals_env.set_threads(cfg.threads)
    torch.manual_seed(cfg.ppo_seed)
    precision = nets.resolve_precision(cfg.precision, cfg.device)  # of the scoring games, as learner.py's
    key = dict(learner.learner_key(cfg), implementation="sb3-contrib MaskablePPO")
    record = dict(key=key, config=dataclasses.asdict(cfg), points=[])
    marks = learner.milestones(cfg.eval_samples, "--eval-samples")
    minute_marks = learner.milestones(cfg.eval_minutes, "--eval-minutes")
    clock, history = learner.LearnerClock(), []

    env = DummyVecEnv([lambda: FloBotGame(cfg) for _ in range(cfg.n_envs)])
    env.seed(1000 + cfg.ppo_seed)
    # --anneal-lr: linear to 0 at --samples, as ppo.train (stable-baselines3 passes the share of the budget left)
    learning_rate = (lambda remaining: cfg.lr * remaining) if cfg.anneal_lr else cfg.lr
    model = MaskablePPO(clone_policy_class(cfg.start), env, learning_rate=learning_rate, n_steps=cfg.n_steps,
                        batch_size=cfg.n_envs * cfg.n_steps // cfg.n_minibatches, n_epochs=cfg.update_epochs,
                        gamma=cfg.gamma, gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_coef, ent_coef=cfg.ent_coef,
                        vf_coef=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm, target_kl=cfg.target_kl or None,
                        seed=cfg.ppo_seed, device=cfg.device, verbose=0)

    def score(samples: int, minute_mark=None) -> None:
        name = f"policy_{samples}.pt"
        nets.save_checkpoint(run_dir / name, model.policy.net, dict(learner=key, samples=samples,
                                                                   cpu_seconds=clock.cpu))
        result = evaluate.match(str(run_dir / name), "flobot", cfg.eval_games, cfg.eval_seed, cfg.max_ticks,
                                cfg.step_penalty, cfg.device, precision=precision)
        record["points"].append(dict(samples=samples, minute_mark=minute_mark, policy=name, train_seconds=clock.wall,
                                     cpu_seconds=clock.cpu, precision=precision,
                                     **{k: result[k] for k in ("games", "wins", "draws", "losses", "score",
                                                               "win_rate", "win_ci")}))
        pipeline.write_json(run_dir / "learner.json", record)
        print(f"  {samples:>9,} samples, {clock.cpu / 60:5.1f} CPU min: {evaluate.describe(result)}", flush=True)

    class Milestones(BaseCallback):
        """Scores the policy before each rollout (after the previous update) when a milestone has passed."""

        def _on_rollout_start(self) -> None:
            clock.tick()
            samples, batch = self.model.num_timesteps, cfg.n_envs * cfg.n_steps
            before = history[-1]["cpu_seconds"] if history else 0.0
            history.append(dict(samples=samples, cpu_seconds=clock.cpu, train_seconds=clock.wall))
            nets.write_csv(run_dir / "logs" / "train.csv", history)
            minutes = [m for m in minute_marks if before < m * 60 <= clock.cpu]
            if samples and ([m for m in marks if samples - batch < m <= samples] or minutes):
                score(samples, minutes[-1] if minutes else None)
            clock.resume()

        def _on_step(self) -> bool:
            return clock.cpu + (time.process_time() - clock.last_cpu) < cfg.minutes * 60

    (run_dir / "logs").mkdir(exist_ok=True)
    score(0)
    clock.resume()
    model.learn(total_timesteps=cfg.samples, callback=Milestones())
    clock.tick()
    score(int(model.num_timesteps))
    record["final"] = record["points"][-1]
    pipeline.write_json(run_dir / "learner.json", record)
    return 0


if __name__ == "__main__":
    sys.exit(main())
