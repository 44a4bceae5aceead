"""Counter Self-Play (paper section 3.2) and the conventional self-play baseline.

    python csp.py --game rps        # iterated RPS, section 4.2 (about a minute on 2 CPU cores)
    python csp.py --game generals   # generals.io, section 4.3 (not implemented yet)
    python csp.py                   # every implemented game in turn

RPS: sub-policy 0 is the scripted ``repeat``; sub-policy i is a freshly initialised
MLPPolicy trained with PPO only against the frozen sub-policy i-1 for a fixed number of
iterations, so sub-policies differ in style, not strength. The self-play baseline trains
one network in both seats with the same budget, once per seed. Checkpoints
``csp_<i>.pt`` and ``selfplay_<seed>.pt`` go to the run directory with per-iteration CSV
logs under ``logs/``; a rerun keeps every checkpoint whose stored config matches.
"""
from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
import torch.nn as nn

import ppo
import rps_env


@dataclass
class RPSConfig:
    run_dir: str = field(default="runs/rps", metadata={"help": "where checkpoints and logs go"})
    seed: int = field(default=0, metadata={"help": "sub-policy i trains with seed+i, self-play seed k with seed+k"})
    n_subpolicies: int = field(default=10, metadata={"help": "sub-policies, counting the scripted repeat as 0"})
    selfplay_seeds: int = field(default=3, metadata={"help": "self-play baseline runs"})
    iterations: int = field(default=150, metadata={"help": "PPO iterations per policy (the same for every policy)"})
    n_envs: int = field(default=128, metadata={"help": "games per rollout step"})
    n_steps: int = field(default=2, metadata={"help": "rollout steps per env (one game = 2 steps)"})
    lr: float = field(default=5e-3, metadata={"help": "Adam learning rate, annealed linearly"})
    ent_coef: float = field(default=0.01, metadata={"help": "entropy bonus"})
    network: str = field(default="symmetric", metadata={
        "help": "symmetric: rps_env.SymmetricPolicy; mlp: plain ppo.MLPPolicy", "choices": ["symmetric", "mlp"]})
    hidden: int = field(default=64, metadata={"help": "hidden width of the policy MLP"})
    device: str = field(default="cpu", metadata={"help": "cpu or cuda"})
    threads: int = field(default=1, metadata={"help": "torch CPU threads (1 is fastest for these tiny nets)"})
    force: bool = field(default=False, metadata={"help": "retrain even when a matching checkpoint exists"})
    progress: bool = field(default=True, metadata={"help": "show tqdm progress bars"})

    def training_key(self) -> dict:
        """The fields that decide what a checkpoint contains (not where or how fast it was made)."""
        return {k: v for k, v in dataclasses.asdict(self).items()
                if k not in ("run_dir", "device", "threads", "force", "progress")}


def cached_stage(path: Path, key: dict, force: bool, build: Callable[[], tuple[nn.Module, dict]]) -> tuple[nn.Module, bool]:
    """Load ``path`` if it holds a checkpoint made with ``key``, else build() and save it.

    build() -> (net, metadata). Returns (net, rebuilt). A checkpoint that is corrupt or was
    made with another config is retrained, with a note saying why.
    """
    if not force and path.exists():
        try:
            net, metadata = ppo.load_checkpoint(path)
            if metadata.get("key") == key:
                return net, False
            print(f"{path}: made with another config, retraining")
        except ppo.CheckpointError as e:
            print(f"{e}; retraining")
    net, metadata = build()
    ppo.save_checkpoint(path, net, {**metadata, "key": key})
    return net, True


def rps_ppo_config(cfg: RPSConfig, seed: int) -> ppo.PPOConfig:
    return ppo.PPOConfig(seed=seed, device=cfg.device, iterations=cfg.iterations, n_steps=cfg.n_steps,
                         lr=cfg.lr, ent_coef=cfg.ent_coef)


def train_rps_policy(cfg: RPSConfig, seed: int, opponent: nn.Module | None, log_path: Path,
                     desc: str) -> tuple[nn.Module, dict]:
    """A freshly initialised network trained by PPO against the frozen ``opponent`` (None: self-play)."""
    torch.manual_seed(seed)
    net = (rps_env.SymmetricPolicy(cfg.hidden) if cfg.network == "symmetric"
           else ppo.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS, cfg.hidden))
    ppo_cfg = rps_ppo_config(cfg, seed)
    if opponent is None:
        seats, opponents = (0, 1), {}
    else:
        seats, opponents = (0,), {1: ppo.PolicyAgent(opponent, cfg.device)}
    history = ppo.train(rps_env.RPSEnv(cfg.n_envs), net, ppo_cfg, learner_seats=seats, opponents=opponents,
                        log_path=log_path, desc=desc, progress=cfg.progress)
    metadata = dict(config=dataclasses.asdict(cfg), ppo_config=dataclasses.asdict(ppo_cfg), seed=seed,
                    iterations=cfg.iterations, metrics=history[-1])
    return net.cpu(), metadata


def run_rps(argv: list[str]) -> None:
    cfg = ppo.parse_config(RPSConfig, argv, "Counter Self-Play and self-play on iterated RPS.")
    if cfg.n_subpolicies < 2 or cfg.selfplay_seeds < 0 or cfg.iterations < 1:
        raise ValueError("need --n-subpolicies >= 2, --selfplay-seeds >= 0 and --iterations >= 1")
    torch.set_num_threads(cfg.threads)
    run_dir, key = Path(cfg.run_dir), cfg.training_key()

    repeat = rps_env.TablePolicy.of(rps_env.scripted_table("repeat"))
    previous, rebuilt = cached_stage(run_dir / "csp_0.pt", key, cfg.force,
                                     lambda: (repeat, dict(config=dataclasses.asdict(cfg), scripted="repeat")))
    print("csp_0: scripted repeat")
    for i in range(1, cfg.n_subpolicies):
        against = previous
        # a retrained predecessor invalidates everything trained against it
        net, rebuilt = cached_stage(run_dir / f"csp_{i}.pt", key, cfg.force or rebuilt, lambda: train_rps_policy(
            cfg, cfg.seed + i, against, run_dir / "logs" / f"csp_{i}.csv", f"csp_{i} vs csp_{i - 1}"))
        win = rps_env.win_rate(rps_env.network_table(net), rps_env.network_table(against))
        print(f"csp_{i}: win rate {win:.1%} against csp_{i - 1} (exact){'' if rebuilt else ', kept from last run'}")
        previous = net

    for k in range(cfg.selfplay_seeds):
        seed = cfg.seed + k
        net, rebuilt = cached_stage(run_dir / f"selfplay_{seed}.pt", key, cfg.force, lambda: train_rps_policy(
            cfg, seed, None, run_dir / "logs" / f"selfplay_{seed}.csv", f"self-play seed {seed}"))
        exploit = rps_env.exploitability(rps_env.network_table(net))
        print(f"selfplay_{seed}: exploitability {exploit:.3f} (exact){'' if rebuilt else ', kept from last run'}")


def main(argv: list[str] | None = None) -> int:
    return ppo.run_games(argv, {"rps": run_rps, "generals": None},
                         "Counter Self-Play sub-policies and the self-play baseline.")


if __name__ == "__main__":
    sys.exit(main())
