"""The HASP high-level policy (paper section 3.3) and the evaluation of every agent.

    python hasp.py --game rps        # after python csp.py --game rps
    python hasp.py --game generals   # not implemented yet
    python hasp.py                   # every implemented game in turn

RPS: the high-level policy is computed once, as the paper does for this game: the exact
payoff matrix between the Counter Self-Play sub-policies, then its Nash mixture by
linear programming. HASP plays that mixture (one sub-policy drawn per game), Random
draws the sub-policy uniformly; both are evaluated through their equivalent
behavioural tables, exactly, against the scripted test players, as is each self-play
seed. ``results.json`` in the run directory holds the tables, win rates,
exploitabilities, the mixture and the payoff matrix.
"""
from __future__ import annotations

import json
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import linprog

import ppo
import rps_env


def solve_nash(payoff: np.ndarray) -> tuple[np.ndarray, float]:
    """Maximin mixed strategy of the row player of a zero-sum matrix game.

    payoff (n, m): row player's reward. Solves max_x min_j (x^T payoff)_j over the simplex
    with scipy's HiGHS LP; returns (x (n,), game value).
    """
    payoff = np.asarray(payoff, dtype=np.float64)
    if payoff.ndim != 2 or 0 in payoff.shape or not np.isfinite(payoff).all():
        raise ValueError(f"payoff must be a finite non-empty 2-D matrix, got shape {payoff.shape}")
    n, m = payoff.shape
    # variables (x_1..x_n, v): minimise -v subject to v <= (x^T payoff)_j, sum x = 1, x >= 0
    result = linprog(c=np.r_[np.zeros(n), -1.0],
                     A_ub=np.c_[-payoff.T, np.ones(m)], b_ub=np.zeros(m),
                     A_eq=np.r_[np.ones(n), 0.0][None], b_eq=[1.0],
                     bounds=[(0, None)] * n + [(None, None)], method="highs")
    if not result.success:
        raise ValueError(f"the Nash LP failed: {result.message}")
    x = result.x[:n].clip(min=0)
    return x / x.sum(), float(result.x[-1])


@dataclass
class RPSConfig:
    run_dir: str = field(default="runs/rps", metadata={"help": "where csp.py --game rps saved its checkpoints"})


def load_tables(run_dir: Path, prefix: str) -> dict[int, rps_env.PolicyTable]:
    """{index: exact table} of every ``<prefix>_<index>.pt`` in run_dir, by index."""
    found = {int(m.group(1)): p for p in run_dir.glob(f"{prefix}_*.pt")
             if (m := re.fullmatch(rf"{prefix}_(\d+)\.pt", p.name))}
    return {i: rps_env.network_table(ppo.load_checkpoint(found[i])[0]) for i in sorted(found)}


def evaluate(table: rps_env.PolicyTable) -> dict:
    """Exact win rate against each test player of Table 2, and exact exploitability."""
    return {"policy_table": table.to_json(),
            "winrate": {name: rps_env.win_rate(table, rps_env.scripted_table(player))
                        for name, player in rps_env.TEST_OPPONENTS.items()},
            "exploitability": rps_env.exploitability(table)}


def run_rps(argv: list[str]) -> None:
    cfg = ppo.parse_config(RPSConfig, argv, "Nash mixture of the RPS sub-policies and the Table 2 evaluation.")
    run_dir = Path(cfg.run_dir)
    subpolicies = load_tables(run_dir, "csp")
    if not subpolicies:
        raise FileNotFoundError(f"no sub-policies csp_<i>.pt in {run_dir}; run python csp.py --game rps first")
    if list(subpolicies) != list(range(len(subpolicies))):
        raise ValueError(f"sub-policies in {run_dir} are not numbered 0..n-1: {list(subpolicies)}")
    tables = list(subpolicies.values())
    payoff = rps_env.payoff_matrix(tables)
    mixture, value = solve_nash(payoff)

    agents = {"HASP": evaluate(rps_env.mixture_table(tables, mixture)),
              "Random": evaluate(rps_env.mixture_table(tables, np.full(len(tables), 1 / len(tables))))}
    for seed, table in load_tables(run_dir, "selfplay").items():
        agents[f"Self-Play seed {seed}"] = evaluate(table)
    results = {"agents": agents, "mixture": mixture.tolist(), "payoff": payoff.tolist()}
    ppo.atomic_write(run_dir / "results.json", lambda f: f.write(json.dumps(results, indent=1).encode()))

    print(f"Nash mixture over {len(tables)} sub-policies (game value {value:+.4f}): "
          + " ".join(f"{w:.2f}" for w in mixture))
    for name, r in agents.items():
        wins = " ".join(f"{k}={v:.0%}" for k, v in r["winrate"].items())
        print(f"{name:>18}: {wins}  min={min(r['winrate'].values()):.0%}  exploitability={r['exploitability']:.3f}")
    print(f"wrote {run_dir / 'results.json'} (exact evaluation, no sampling)")


def main(argv: list[str] | None = None) -> int:
    return ppo.run_games(argv, {"rps": run_rps, "generals": None},
                         "HASP high-level policy and evaluation against the test players.")


if __name__ == "__main__":
    sys.exit(main())
