"""Tables and figures of the paper, ours beside the paper's.

    python plots.py --game rps        # after csp.py and hasp.py --game rps
    python plots.py --game generals   # not implemented yet
    python plots.py                   # every implemented game in turn

RPS writes to the run directory: ``tables.md`` (Table 1, Table 2 and the sub-policy
chain, also printed), ``tsne.png`` (t-SNE of the sub-policies' behaviour, section 4.2)
and ``payoff.png`` (the payoff matrix the Nash mixture was solved on).
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display needed
import matplotlib.pyplot as plt
import numpy as np
from sklearn.manifold import TSNE

import hasp
import ppo
import rps_env

# The paper's published numbers (section 4.2), quoted for comparison only.
PAPER_TABLE1 = [0.32, 0.26, 0.35, 0.0, 0.07, 0.0, 0.0, 0.0, 0.0, 0.0]  # sub-policies 1..10
PAPER_TABLE2 = {  # win rate (%) against R P S repeat c c2 c3 c4, then min
    "HASP": [49, 47, 50, 49, 52, 54, 48, 48, 47],
    "Random": [42, 50, 45, 45, 51, 56, 48, 49, 42],
    "Self-Play run 1": [92, 20, 100, 70, 43, 20, 66, 60, 20],
    "Self-Play run 2": [75, 100, 10, 62, 39, 41, 77, 47, 10],
    "Self-Play run 3": [89, 13, 59, 53, 78, 45, 28, 51, 13],
}


@dataclass
class RPSConfig:
    run_dir: str = field(default="runs/rps", metadata={"help": "where csp.py and hasp.py --game rps wrote"})
    seed: int = field(default=0, metadata={"help": "seeds the sampled behaviour vectors and t-SNE"})
    tsne_points: int = field(default=12, metadata={"help": "t-SNE points per sub-policy"})
    tsne_games: int = field(default=30, metadata={"help": "sampled moves per observation behind each point"})


def markdown_table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


def nearest_scripted(table: rps_env.PolicyTable) -> tuple[str, float]:
    """The scripted player whose table is closest (mean total-variation distance over the 10 observations)."""
    def rows(t):
        return np.vstack([t.turn1, t.turn2.reshape(9, 3)])
    distances = {name: 0.5 * np.abs(rows(table) - rows(rps_env.scripted_table(name))).sum(1).mean()
                 for name in rps_env.SCRIPTED_NAMES if name != "counter"}
    best = min(distances, key=distances.get)
    return best, float(distances[best])


def rps_tables(results: dict, tables: list[rps_env.PolicyTable]) -> str:
    n = len(results["mixture"])
    columns = list(rps_env.TEST_OPPONENTS)
    table1 = markdown_table(["sub-policy"] + [str(i + 1) for i in range(max(n, 10))], [
        ["paper"] + [f"{p:.2f}" for p in PAPER_TABLE1] + [""] * (n - 10),
        ["ours"] + [f"{p:.2f}" for p in results["mixture"]] + [""] * (10 - n)])

    def ours(name: str, r: dict) -> list:
        wins = [round(100 * r["winrate"][c]) for c in columns]
        return [f"{name} (ours)"] + wins + [min(wins), f"{r['exploitability']:.3f}"]

    agents = results["agents"]
    rows = []
    for name in ("HASP", "Random"):
        rows += [[f"{name} (paper)"] + PAPER_TABLE2[name] + ["-"], ours(name, agents[name])]
    rows += [[f"{name} (paper)"] + v + ["-"] for name, v in PAPER_TABLE2.items() if name.startswith("Self")]
    rows += [ours(name, r) for name, r in agents.items() if name.startswith("Self")]
    table2 = markdown_table(["win rate (%)"] + columns + ["min", "exploitability"], rows)

    payoff = np.asarray(results["payoff"])
    chain_rows = []
    for i, table in enumerate(tables):
        nearest, distance = nearest_scripted(table)
        win = "-" if i == 0 else f"{50 * (1 + payoff[i, i - 1]):.1f}"
        chain_rows.append([i + 1, "scripted" if i == 0 else i, win, nearest, f"{distance:.2f}"])
    chain = markdown_table(["sub-policy", "trained against", "win rate vs it (%)", "nearest scripted player",
                            "distance"], chain_rows)
    return "\n\n".join([
        "### Table 1: Nash mixture over the sub-policies",
        "Sub-policy k is `csp_{k-1}.pt` (1 = the scripted repeat).", table1,
        "### Table 2: win rate against the scripted test players",
        "Win rate = (wins + draws/2) / games, computed exactly from the policy tables (no sampling); "
        "exploitability = the best response's expected reward (0 at the equilibrium). "
        "The paper reports no exploitability.", table2,
        "### Counter Self-Play chain",
        "Win rate of each sub-policy against the one it was trained against (exact); distance = mean "
        "total-variation distance to the nearest scripted player over the 10 observations.", chain]) + "\n"


def behaviour_samples(table: rps_env.PolicyTable, n_points: int, n_games: int,
                      rng: np.random.Generator) -> np.ndarray:
    """(n_points, 30): per point, the move frequencies of n_games sampled moves at each of the
    10 observations, i.e. the policy as an observer would measure it from n_games games."""
    probs = np.vstack([table.turn1, table.turn2.reshape(9, 3)])  # (10, 3)
    counts = rng.multinomial(n_games, probs, size=(n_points, 10))  # (n_points, 10, 3)
    return (counts / n_games).reshape(n_points, 30)


def plot_tsne(path: Path, tables: list[rps_env.PolicyTable], cfg: RPSConfig) -> None:
    rng = np.random.default_rng(cfg.seed)
    points = np.vstack([behaviour_samples(t, cfg.tsne_points, cfg.tsne_games, rng) for t in tables])
    labels = np.repeat(np.arange(1, len(tables) + 1), cfg.tsne_points)
    embedding = TSNE(n_components=2, perplexity=min(30.0, (len(points) - 1) / 3), init="pca",
                     random_state=cfg.seed).fit_transform(points)
    fig, ax = plt.subplots(figsize=(6, 5))
    colours = plt.get_cmap("tab10" if len(tables) <= 10 else "tab20")
    for k in range(1, len(tables) + 1):
        e = embedding[labels == k]
        ax.scatter(e[:, 0], e[:, 1], s=18, color=colours((k - 1) % colours.N), label=str(k))
        for x, y in e:
            ax.annotate(str(k), (x, y), fontsize=6, ha="center", va="bottom")
    ax.set_title(f"t-SNE of the RPS sub-policies ({cfg.tsne_points} points each, "
                 f"{cfg.tsne_games} sampled moves per observation)", fontsize=8)
    ax.legend(title="sub-policy", fontsize=7, title_fontsize=7, loc="best")
    ax.set_xticks([]), ax.set_yticks([])
    fig.tight_layout()
    ppo.atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=130))
    plt.close(fig)


def plot_payoff(path: Path, payoff: np.ndarray) -> None:
    n = len(payoff)
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    image = ax.imshow(payoff, cmap="RdBu", vmin=-1, vmax=1)
    for i in range(n):
        for j in range(n):
            ax.text(j, i, f"{payoff[i, j]:.2f}", ha="center", va="center", fontsize=6)
    ax.set_xticks(range(n), [str(k + 1) for k in range(n)])
    ax.set_yticks(range(n), [str(k + 1) for k in range(n)])
    ax.set_xlabel("column sub-policy")
    ax.set_ylabel("row sub-policy")
    ax.set_title("Exact expected reward of row against column", fontsize=9)
    fig.colorbar(image)
    fig.tight_layout()
    ppo.atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=130))
    plt.close(fig)


def run_rps(argv: list[str]) -> None:
    cfg = ppo.parse_config(RPSConfig, argv, "Tables 1 and 2, the t-SNE figure and the payoff heatmap for RPS.")
    if cfg.tsne_points < 1 or cfg.tsne_games < 1:
        raise ValueError("--tsne-points and --tsne-games must be at least 1")
    run_dir = Path(cfg.run_dir)
    results_path = run_dir / "results.json"
    if not results_path.is_file():
        raise FileNotFoundError(f"{results_path} does not exist; run python hasp.py --game rps first")
    try:
        results = json.loads(results_path.read_text())
        payoff = np.asarray(results["payoff"], dtype=np.float64)
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{results_path} is not a results file of hasp.py --game rps: {e}") from None
    tables = list(hasp.load_tables(run_dir, "csp").values())
    if len(tables) != len(payoff):
        raise ValueError(f"{run_dir} holds {len(tables)} sub-policies but {results_path} was computed on "
                         f"{len(payoff)}; rerun python hasp.py --game rps")
    text = rps_tables(results, tables)
    ppo.atomic_write(run_dir / "tables.md", lambda f: f.write(text.encode()))
    plot_tsne(run_dir / "tsne.png", tables, cfg)
    plot_payoff(run_dir / "payoff.png", payoff)
    print(text)
    print(f"wrote {run_dir / 'tables.md'}, {run_dir / 'tsne.png'}, {run_dir / 'payoff.png'}")


def main(argv: list[str] | None = None) -> int:
    return ppo.run_games(argv, {"rps": run_rps, "generals": None}, "Tables and figures of the paper.")


if __name__ == "__main__":
    sys.exit(main())
