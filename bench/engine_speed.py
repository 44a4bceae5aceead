"""How fast the engine steps: ticks per second of ``generals_env.GeneralsEnv`` on 12x12.

    python bench/engine_speed.py [--seconds 3] [--seed 0]

One tick = both players act, the observations and masks of both produced; with the classic
planes and with the memory planes, under each move order (the memory planes under the classic
order only); the cost of picking random legal moves is timed separately.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numba

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from generals_env import RULES, GeneralsEnv, RandomLegalMover  # noqa: E402


def bench(n_envs_list=(1, 1024), seconds=3.0, seed=0, memories=(False, True), rules_list=RULES):
    """Ticks per second of GeneralsEnv on 12x12 (one tick = both players act, obs and masks of
    both produced), with the classic planes and with the memory planes, under each move order
    (the memory planes under the classic order only); the cost of picking random legal moves is
    timed separately."""
    results = {}
    cases = [(n, m, r) for r in rules_list for m in memories for n in n_envs_list if r == "classic" or not m]
    for n_envs, memory, rules in cases:
        env = GeneralsEnv(n_envs, seed=seed, memory=memory, rules=rules)
        mover = RandomLegalMover(seed)
        obs, info = env.reset()
        for _ in range(5):  # warm-up (compilation)
            obs, _, _, _, info = env.step(mover(info["action_mask"]))
        steps, env_time, pick_time = 0, 0.0, 0.0
        while env_time + pick_time < seconds:
            t0 = time.perf_counter()
            actions = mover(info["action_mask"])
            t1 = time.perf_counter()
            obs, _, _, _, info = env.step(actions)
            t2 = time.perf_counter()
            pick_time += t1 - t0
            env_time += t2 - t1
            steps += 1
        result = results[n_envs, memory, rules] = dict(ticks_per_s=steps * n_envs / env_time,
                                                       pick_ticks_per_s=steps * n_envs / pick_time)
        print(f"n_envs={n_envs:5d}, {rules} rules, {'memory' if memory else 'classic'} planes: "
              f"{result['ticks_per_s']:12,.0f} "
              f"ticks/s (engine: step + obs + masks, both players); random-legal picking alone "
              f"{result['pick_ticks_per_s']:12,.0f} ticks/s")
    print(f"numba threads: {numba.get_num_threads()}")
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="time per batch size (default: 3)")
    parser.add_argument("--seed", type=int, default=0, help="seed (default: 0)")
    args = parser.parse_args(argv)
    bench(seconds=args.seconds, seed=args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
