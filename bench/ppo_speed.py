"""How fast PPO trains on 12x12 generals, beside the network-only bound.

    python bench/ppo_speed.py                  # fp32 and bf16 in turn, where the CPU has bf16 units
    python bench/ppo_speed.py --channels 64 --n-head 2

End-to-end PPO self-play samples/s against the same network's rollout and update passes on the
same batch sizes (the bound), the network's FLOPs per sample and the measured matmul peak.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn as nn
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from nets import (CORES, PRECISIONS, ConvPolicy, autocast, check_device, masked_log_probs, memory_size,  # noqa: E402
                  policy_step, resolve_precision, sample_actions)
from options import parse_config  # noqa: E402
from ppo import PPOConfig, compiled, train  # noqa: E402

@dataclass
class BenchConfig:
    n_envs: int = field(default=64, metadata={"help": "parallel 12x12 self-play games"})
    n_steps: int = field(default=32, metadata={"help": "steps per env per rollout"})
    iterations: int = field(default=4, metadata={"help": "timed PPO iterations (after one warm-up)"})
    channels: int = field(default=32, metadata={"help": "ConvPolicy width"})
    n_head: int = field(default=1, metadata={"help": "ConvPolicy's head depth: conv layers of each head (the "
                                                    "pipeline's clone has 2)"})
    device: str = field(default="cpu", metadata={"help": "cpu or cuda"})
    seed: int = field(default=1, metadata={"help": "seed"})
    precision: str = field(default="both", metadata={"help": "fp32, bf16, or both in turn",
                                                      "choices": [*PRECISIONS, "both"]})
    memory: bool = field(default=False, metadata={"help": "observations with the memory planes (31 instead of 18)"})
    core: str = field(default="none", metadata={"help": "ConvPolicy's core: none, or gru (a memory through the game)",
                                                "choices": list(CORES)})
    compile: bool = field(default=False, metadata={"help": "torch.compile the network (inductor) in both loops"})


def flops_per_sample(net: nn.Module, obs: torch.Tensor) -> float:
    """Multiply-adds x 2 of one forward pass per board, counted over every Conv2d and Linear layer
    of ``net`` on ``obs`` (B, C, H, W): (output elements) x (inputs per output) x 2, divided by B.
    A PPO update costs about 3x this per sample and pass (forward, and backward's two products)."""
    total = [0.0]

    def count(module, inputs, output):
        if isinstance(module, nn.Conv2d):
            per_output = module.in_channels // module.groups * module.kernel_size[0] * module.kernel_size[1]
        else:
            per_output = module.in_features
        total[0] += 2.0 * output.numel() * per_output

    hooks = [m.register_forward_hook(count) for m in net.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    try:
        with torch.no_grad():
            policy_step(net, obs)
    finally:
        for h in hooks:
            h.remove()
    return total[0] / len(obs)


def matmul_peak(precision: str, device: str | torch.device, n: int = 2048, repeats: int = 5) -> float:
    """FLOP/s of an n x n matmul in ``precision`` on this device and thread count: the measured
    peak the network's passes are compared against."""
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    a, b = (torch.randn(n, n, device=device, dtype=dtype) for _ in range(2))
    times = []
    for _ in range(repeats + 1):
        if str(device).startswith("cuda"):
            torch.cuda.synchronize()
        start = time.perf_counter()
        a @ b
        if str(device).startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return 2.0 * n ** 3 / float(np.median(times[1:]))


def bench(cfg: BenchConfig, precision: str = "fp32") -> dict:
    """End-to-end PPO self-play samples/s on 12x12 generals beside the network-only bound:
    the same network's rollout forward passes and update forward+backward passes on the
    same batch sizes and real observations. The two are timed alternately, one PPO
    iteration then one bound iteration, so load from other processes hits both alike;
    medians after one warm-up round of each."""
    import generals_env  # the benchmark is about the generals loop; RPS is too small to matter

    def timed(fn) -> float:
        if cfg.device.startswith("cuda"):
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if cfg.device.startswith("cuda"):
            torch.cuda.synchronize()
        return time.perf_counter() - start

    device = torch.device(cfg.device)
    env = generals_env.GeneralsEnv(cfg.n_envs, height=12, width=12, n_players=2, seed=cfg.seed, memory=cfg.memory)
    torch.manual_seed(cfg.seed)
    model = ConvPolicy(env.n_channels, channels=cfg.channels, n_head=cfg.n_head, core=cfg.core).to(device)
    net = compiled(model) if cfg.compile else model  # the first call of each batch shape compiles
    ppo_cfg = PPOConfig(seed=cfg.seed, device=cfg.device, iterations=1, n_steps=cfg.n_steps, precision=precision)
    samples = cfg.n_steps * cfg.n_envs * 2
    minibatch = samples // ppo_cfg.n_minibatches

    obs, info = env.reset(seed=cfg.seed)
    for _ in range(20):  # a few ticks in, so the planes are not all empty
        obs, _, _, _, info = env.step(np.full((cfg.n_envs, 2), generals_env.pass_action(12, 12)))
    step_obs = torch.as_tensor(obs, device=device).flatten(0, 1)
    step_mask = torch.as_tensor(info["action_mask"], device=device).flatten(0, 1)
    reps = -(-minibatch // len(step_obs))
    mb_obs, mb_mask = step_obs.repeat(reps, 1, 1, 1)[:minibatch], step_mask.repeat(reps, 1)[:minibatch]
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-4)

    def network_only():
        memory = None
        with torch.no_grad():
            for _ in range(cfg.n_steps):
                with autocast(precision, device):
                    logits, _, memory = policy_step(net, step_obs, memory)
                sample_actions(masked_log_probs(logits, step_mask))
        for _ in range(ppo_cfg.update_epochs * ppo_cfg.n_minibatches):
            with autocast(precision, device):
                if memory_size(net):  # the same boards replayed as (ticks, games), as the update does
                    games = len(mb_obs) // cfg.n_steps
                    logits, value, _ = net.sequence(mb_obs[:games * cfg.n_steps].view(cfg.n_steps, games, *obs.shape[2:]),
                                                    torch.zeros(games, memory_size(net), device=device),
                                                    torch.zeros(cfg.n_steps, games, dtype=torch.bool, device=device))
                    logits, value = logits.flatten(0, 1), value.flatten()
                    mask = mb_mask[:games * cfg.n_steps]
                else:
                    logits, value = net(mb_obs)
                    mask = mb_mask
            loss = masked_log_probs(logits, mask).mean() + value.mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()

    ppo_times, bound_times = [], []
    for _ in tqdm(range(cfg.iterations + 1), desc=f"bench {precision}: PPO iteration, then the bound"):
        ppo_times.append(timed(lambda: train(env, net, ppo_cfg, learner_seats=(0, 1), progress=False)))
        bound_times.append(timed(network_only))
    end_to_end = samples / float(np.median(ppo_times[1:]))
    bound = samples / float(np.median(bound_times[1:]))
    # per sample: one rollout forward pass, and update_epochs passes of forward + backward (3x)
    flops = flops_per_sample(model, step_obs[:8]) * (1 + 3 * ppo_cfg.update_epochs)
    peak = matmul_peak(precision, device)
    return dict(end_to_end_samples_per_s=end_to_end, network_bound_samples_per_s=bound,
                fraction_of_bound=end_to_end / bound, flops_per_sample=flops,
                network_flops_per_s=flops * bound, matmul_peak_flops_per_s=peak,
                n_envs=cfg.n_envs, n_steps=cfg.n_steps,
                batch=samples, minibatch=minibatch, device=cfg.device, threads=torch.get_num_threads(),
                precision=precision)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cfg = parse_config(BenchConfig, argv, "Time PPO self-play on 12x12 generals against the network-only bound.")
    try:
        check_device(cfg.device)
        precisions = PRECISIONS if cfg.precision == "both" else (cfg.precision,)
        chosen = [resolve_precision(p, cfg.device) for p in precisions]
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for precision in dict.fromkeys(chosen):
        result = bench(cfg, precision)
        print(f"{precision}{', compiled' if cfg.compile else ''}, {'memory' if cfg.memory else 'classic'} planes, "
              f"width {cfg.channels}, head depth {cfg.n_head}, core {cfg.core}: end to end "
              f"{result['end_to_end_samples_per_s']:.0f} samples/s, network-only bound "
              f"{result['network_bound_samples_per_s']:.0f} samples/s, ratio {result['fraction_of_bound']:.0%} "
              f"(batch {result['batch']}, minibatch {result['minibatch']}, {result['device']}, "
              f"{result['threads']} threads); {result['flops_per_sample'] / 1e6:.1f} MFLOP per sample, the network "
              f"passes at {result['network_flops_per_s'] / 1e9:.1f} GFLOP/s against a {precision} matmul's "
              f"{result['matmul_peak_flops_per_s'] / 1e9:.0f} GFLOP/s "
              f"({result['network_flops_per_s'] / result['matmul_peak_flops_per_s']:.1%})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
