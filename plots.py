"""Tables and figures of the paper, ours beside the paper's.

    python plots.py --game rps        # after csp.py and hasp.py --game rps
    python plots.py --game generals   # after csp.py and hasp.py --game generals
    python plots.py                   # both games in turn, RPS first

RPS writes to the run directory: ``tables.md`` (Table 1, Table 2 and the sub-policy
chain, also printed), ``tsne.png`` (t-SNE of the sub-policies' behaviour, section 4.2)
and ``payoff.png`` (the payoff matrix the Nash mixture was solved on).

Generals writes ``tables.md`` (Tables 3, 4 and 5 and the win rates against FloBot, the
paper's numbers beside ours), ``tsne.png`` (the sub-policies' action distributions on a
fixed, seeded set of probe states), ``learning_curves.png`` (each CSP generation) and
``hasp_vs_flobot.gif`` (one game of HASP against FloBot).
"""
from __future__ import annotations

import csv
import json
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display needed
import matplotlib.pyplot as plt
import numpy as np
import torch
from sklearn.manifold import TSNE

import flobot
import generals_env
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


# =========================================================================== generals.io

# The paper's generals numbers (section 4.3), quoted for comparison only.
PAPER_TABLE3 = {"trained vs. all": [-0.67, -0.87, -0.73], "best sub-policy": [-0.45, -0.73, -0.58]}
PAPER_TABLE4 = {  # reward [spread] against expand_left, expand_right, expand_more, FloBot, min
    "HASP": ["-0.63 [0.04]", "-0.44 [0.02]", "-0.33 [0.08]", "-0.23 [0.1]", "-0.63 [0.4]"],
    "Random-Ens": ["-0.64", "-0.46", "-0.36", "-0.22", "-0.64"],
    "Self-Play": ["-0.75 [0.11]", "-0.64 [0.11]", "-0.34 [0.04]", "-0.034 [0.05]", "-0.77 [0.08]"],
}
PAPER_TABLE5 = [0.14, 0.2, 0.18, 0.22, 0.12, 0.14]
PAPER_FLOBOT_WIN_RATE = 0.77


@dataclass
class GeneralsConfig:
    run_dir: str = field(default="runs/generals", metadata={"help": "where csp.py and hasp.py --game generals wrote"})
    seed: int = field(default=0, metadata={"help": "seeds the probe states, t-SNE and the GIF game"})
    probe_states: int = field(default=64, metadata={"help": "probe states behind the t-SNE"})
    tsne_points: int = field(default=8, metadata={"help": "t-SNE points per sub-policy (probe states split into groups)"})
    gif_ticks: int = field(default=300, metadata={"help": "longest GIF game, in ticks"})


def read_json(path: Path, made_by: str) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; run {made_by} first")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from None


def score(result: dict) -> str:
    """A play_games result's score in percent with its 95% half-width."""
    return f"{100 * result['score']:.1f} +- {100 * result['score_ci']:.1f}"


def wdl(result: dict) -> str:
    return f"{result['wins']} / {result['draws']} / {result['losses']}"


def generals_phase1_tables(csp_results: dict) -> str:
    """The warm start, the CSP chain and the held-out agents' land, from csp_results.json."""
    evaluations = csp_results["evaluations"]
    bc = markdown_table(["BC agent against", "games", "W / D / L", "score % (95% CI)", "reward (95% CI)"], [
        [name, r["games"], wdl(r), score(r), f"{r['mean_reward']:+.2f} +- {r['reward_ci']:.2f}"]
        for name, r in (("FloBot", evaluations["bc_vs_flobot"]), ("random mover", evaluations["bc_vs_random"]))])
    chain = sorted((int(m.group(1)), r) for name, r in evaluations.items()
                   if (m := re.fullmatch(r"csp_(\d+)_vs_csp_(\d+)", name)) and int(m.group(2)) == int(m.group(1)) - 1)
    chain_rows = [["score % vs its predecessor (95% CI)"] + [score(r) for _, r in chain],
                  ["W / D / L"] + [wdl(r) for _, r in chain]]
    if all(f"bc_vs_csp_{i - 1}" in evaluations for i, _ in chain):  # absent from older runs' results
        chain_rows.append(["its start (BC) vs the same opponent"] + [score(evaluations[f"bc_vs_csp_{i - 1}"])
                                                                     for i, _ in chain])
    chain_table = markdown_table(["generation"] + [f"csp_{i}" for i, _ in chain], chain_rows)
    land = markdown_table(["agent", "left", "right", "top", "bottom"], [
        [name] + [f"{100 * shares[half]:.1f}%" for half in ("left", "right", "top", "bottom")]
        for name, shares in csp_results["heldout_land"].items()])
    games = chain[0][1]["games"] if chain else 0
    return "\n\n".join([
        "### Behavioural cloning warm start",
        f"Held-out action accuracy {100 * csp_results['bc']['val_accuracy']:.1f}% on "
        f"{csp_results['bc']['samples']:,} FloBot samples; score = (wins + draws/2) / games.", bc,
        "### Counter Self-Play: each generation against the one it was trained against",
        f"{games} games per generation, seats alternated.", chain_table,
        "### Held-out agents: share of their land in each half of the board",
        "Averaged over every tick of self-play games (the agent in both seats).", land]) + "\n\n"


def generals_tables(csp_results: dict, results: dict) -> str:
    table3 = csp_results["table3"]
    t3 = markdown_table(["reward", "1", "2", "3"], [
        ["trained vs. all (paper)"] + PAPER_TABLE3["trained vs. all"],
        ["trained vs. all (ours)"] + [f"{table3[j]['trained_vs_all']:+.2f}" for j in "123"],
        ["best sub-policy (paper)"] + PAPER_TABLE3["best sub-policy"],
        ["best sub-policy (ours)"] + [f"{table3[j]['best_subpolicy']:+.2f} (csp_{table3[j]['best_subpolicy_index']})"
                                      for j in "123"]])
    opponents = ["expand_left", "expand_right", "expand_more", "FloBot"]
    table4 = results["table4"]

    def cell(r):
        return f"{r['reward']:+.2f} [{r['reward_spread']:.2f}]"
    rows = []
    for method in ("HASP", "Random-Ens", "Self-Play"):
        rows += [[f"{method} (paper)"] + PAPER_TABLE4[method],
                 [f"{method} (ours)"] + [cell(table4[method][o]) for o in opponents + ["min"]]]
    t4 = markdown_table(["reward achieved"] + opponents + ["min"], rows)
    win_rows = [[method] + [f"{100 * table4[method][o]['win_rate']:.1f} ({100 * table4[method][o]['win_ci'][0]:.1f}-"
                            f"{100 * table4[method][o]['win_ci'][1]:.1f})" for o in opponents]
                for method in ("HASP", "Random-Ens", "Self-Play")]
    wins = markdown_table(["win rate % (95% CI)"] + opponents, win_rows)
    freq = results["table5"]["expand_left"]
    n = max(len(freq), len(PAPER_TABLE5))
    t5 = markdown_table(["sub-policies"] + [str(i + 1) for i in range(n)], [
        ["paper"] + [f"{p:.2f}" for p in PAPER_TABLE5] + [""] * (n - len(PAPER_TABLE5)),
        ["ours"] + [f"{p:.2f}" for p in freq] + [""] * (n - len(freq))])
    curve = markdown_table(["policy", "PPO samples", "W / D / L", "score % (95% CI)"], [
        [p["policy"], f"{p['samples']:,}", wdl(p), score(p)] for p in results["flobot_budget_curve"]])
    flobot_row = table4["HASP"]["FloBot"]
    games = results["evaluations"]
    per_pair = next(iter(games.values()))["FloBot"]["games"]
    return generals_phase1_tables(csp_results) + "\n\n".join([
        "### Table 3: reward of an agent trained against sub-policies 1-3 together, and of the best sub-policy",
        "Reward = the paper's (+1 win, -1 loss, -0.005 per other tick), mean over games; column j = "
        "against sub-policy j (`csp_j.pt`).", t3,
        "### Table 4: reward against the held-out agents and FloBot",
        f"Mean reward per game, [spread] = standard deviation over training seeds; {per_pair} games per "
        "agent and opponent, seats alternated, the same seeded maps for every agent.", t4,
        "Win rates, pooled over seeds, with 95% Wilson intervals:", wins,
        f"**HASP against FloBot: {100 * flobot_row['win_rate']:.1f}% wins (95% CI {100 * flobot_row['win_ci'][0]:.1f}-"
        f"{100 * flobot_row['win_ci'][1]:.1f}%, {flobot_row['games']} games); paper: {100 * PAPER_FLOBOT_WIN_RATE:.0f}%.**",
        "### Table 5: how often HASP picks each sub-policy against `expand_left`",
        "Sub-policy k is `csp_{k-1}.pt` (1 = the achievement-seeded sub-policy); mean over HASP seeds.", t5,
        "### Strength against FloBot as a function of training budget",
        "The BC warm start, then the self-play baseline (seed 0) after each round" + (
            f" (rounds past the baseline's {results['selfplay_samples']:,} samples come from `csp.py --curve-rounds`)"
            if "selfplay_samples" in results else "") + "; score = (wins + draws/2) / games.",
        curve]) + "\n"


def probe_observations(subs: list, cfg: GeneralsConfig, max_ticks: int) -> np.ndarray:
    """A fixed, seeded set of game states: games between randomly chosen sub-policies, with
    seat 0's observation taken at spread-out ticks. Returns (probe_states, C, H, W) int16."""
    rng = np.random.default_rng(cfg.seed)
    bank = hasp.SubPolicyBank(subs)
    env = generals_env.GeneralsEnv(cfg.probe_states, max_ticks=max_ticks, seed=cfg.seed)
    obs, info = env.reset()
    take_at = rng.integers(20, 150, size=cfg.probe_states)
    probes = np.zeros((cfg.probe_states, *obs.shape[2:]), dtype=obs.dtype)
    torch.manual_seed(cfg.seed)
    for tick in range(int(take_at.max()) + 1):
        hit = take_at == tick
        probes[hit] = obs[hit, 0]
        choice = rng.integers(len(subs), size=2 * cfg.probe_states)
        actions = bank.act(obs.reshape(-1, *obs.shape[2:]), info["action_mask"].reshape(2 * cfg.probe_states, -1), choice)
        obs, _, _, _, info = env.step(actions.reshape(cfg.probe_states, 2))
    return probes


def plot_generals_tsne(path: Path, subs: list, probes: np.ndarray, cfg: GeneralsConfig) -> None:
    """Each point: one sub-policy's action distributions on one group of probe states."""
    groups = np.array_split(np.arange(len(probes)), cfg.tsne_points)
    points, labels = [], []
    with torch.no_grad():
        for k, net in enumerate(subs):
            probs = torch.softmax(net.eval()(torch.as_tensor(probes))[0], dim=-1).numpy()
            for g in groups:
                points.append(probs[g].reshape(-1))
                labels.append(k + 1)
    points, labels = np.array(points), np.array(labels)
    embedding = TSNE(n_components=2, perplexity=min(10.0, (len(points) - 1) / 3), init="pca",
                     random_state=cfg.seed).fit_transform(points)
    fig, ax = plt.subplots(figsize=(6, 5))
    colours = plt.get_cmap("tab10")
    for k in range(1, len(subs) + 1):
        e = embedding[labels == k]
        ax.scatter(e[:, 0], e[:, 1], s=22, color=colours((k - 1) % 10), label=str(k))
        for x, y in e:
            ax.annotate(str(k), (x, y), fontsize=6, ha="center", va="bottom")
    ax.set_title(f"t-SNE of the generals sub-policies ({cfg.tsne_points} points each: action distributions "
                 f"on {len(probes) // cfg.tsne_points} probe states)", fontsize=8)
    ax.legend(title="sub-policy", fontsize=7, title_fontsize=7)
    ax.set_xticks([]), ax.set_yticks([])
    fig.tight_layout()
    ppo.atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=130))
    plt.close(fig)


def plot_learning_curves(path: Path, run_dir: Path, n_subs: int) -> None:
    """Training win rate (against the frozen predecessor) and mean true return per PPO iteration."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for i in range(1, n_subs):
        log = run_dir / "logs" / f"csp_{i}.csv"
        if not log.is_file():
            continue
        with open(log) as f:
            rows = list(csv.DictReader(f))
        samples = [int(r["samples"]) for r in rows]
        axes[0].plot(samples, [float(r["win_rate"]) for r in rows], label=f"csp_{i} vs csp_{i - 1}")
        axes[1].plot(samples, [float(r["mean_return"]) for r in rows], label=f"csp_{i}")
    axes[0].set_ylabel("win rate in training games (wins + draws/2)")
    axes[1].set_ylabel("mean game return (+1 win, -1 loss)")
    for ax in axes:
        ax.set_xlabel("training samples")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Counter Self-Play generations on 12x12 generals", fontsize=10)
    fig.tight_layout()
    ppo.atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)


def plot_flobot_budget(path: Path, results: dict) -> None:
    """Score against FloBot (wins + draws/2, 95% interval) against PPO training samples: the BC
    warm start, the self-play baseline after each round, and HASP (all its sub-policies' samples
    plus its own), beside the paper's 77% win rate."""
    curve = results["flobot_budget_curve"]
    samples = np.array([p["samples"] for p in curve], dtype=np.float64)
    score = np.array([p["score"] for p in curve])
    ci = np.array([p["score_ci"] for p in curve])
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.errorbar(samples, 100 * score, yerr=100 * ci, marker="o", capsize=3,
                label=f"BC, then self-play seed 0 after each round ({curve[0]['games']} games each)")
    hasp_row = results["table4"]["HASP"]["FloBot"]
    low, high = hasp_row["win_ci"]
    ax.errorbar([results["hasp_total_samples"]], [100 * hasp_row["win_rate"]],
                yerr=[[100 * (hasp_row["win_rate"] - low)], [100 * (high - hasp_row["win_rate"])]], marker="s",
                color="tab:red", capsize=3, linestyle="none", label=f"HASP win rate ({hasp_row['games']} games)")
    ax.axhline(100 * PAPER_FLOBOT_WIN_RATE, color="grey", linestyle="--", label="paper: HASP wins 77%")
    if "selfplay_samples" in results:  # rounds past it come from csp.py --curve-rounds
        ax.axvline(results["selfplay_samples"], color="tab:green", linestyle=":", label="self-play baseline's budget")
    ax.set_xlabel("PPO training samples")
    ax.set_ylabel("% against FloBot")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Strength against FloBot as a function of training budget", fontsize=9)
    fig.tight_layout()
    ppo.atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)


def hasp_vs_flobot_gif(path: Path, meta, subs: list, cfg: GeneralsConfig, max_ticks: int) -> dict:
    """One seeded game of HASP (seat 0) against FloBot (seat 1), every second tick, as a GIF."""
    env = generals_env.GeneralsEnv(1, max_ticks=min(max_ticks, cfg.gif_ticks), seed=cfg.seed, autoreset=False)
    torch.manual_seed(cfg.seed)
    player = hasp.HASPPlayer(meta, hasp.SubPolicyBank(subs), 1, 0, seed=cfg.seed)
    bot = flobot.FloBotAgent(1, 1)
    obs, info = env.reset()
    frames = [env.render_rgb(0)]
    while info["active"][0]:
        actions = np.full((1, 2), env.pass_action, dtype=np.int64)
        player.place(player.act(env, obs, info["action_mask"]), actions)
        bot.place(bot.act(env, obs, info["action_mask"]), actions)
        obs, _, terminated, truncated, info = env.step(actions)
        if env.tick[0] % 2 == 0 or not info["active"][0]:
            frames.append(env.render_rgb(0))
    generals_env.save_gif(frames, str(path), fps=12)
    return dict(winner=int(info["winner"][0]), ticks=int(info["episode_ticks"][0]))


def run_generals(argv: list[str]) -> None:
    cfg = ppo.parse_config(GeneralsConfig, argv, "Tables 3-5, the t-SNE figure, learning curves and a GIF for generals.")
    if cfg.probe_states < cfg.tsne_points or cfg.tsne_points < 2:
        raise ValueError("need --tsne-points >= 2 and --probe-states >= --tsne-points")
    run_dir = Path(cfg.run_dir)
    csp_results = read_json(run_dir / "csp_results.json", "python csp.py --game generals")
    results = read_json(run_dir / "results.json", "python hasp.py --game generals")
    subs, _, csp_config = hasp.load_generals_artefacts(run_dir)
    text = generals_tables(csp_results, results)
    ppo.atomic_write(run_dir / "tables.md", lambda f: f.write(text.encode()))
    probes = probe_observations(subs, cfg, csp_config["max_ticks"])
    plot_generals_tsne(run_dir / "tsne.png", subs, probes, cfg)
    plot_learning_curves(run_dir / "learning_curves.png", run_dir, len(subs))
    plot_flobot_budget(run_dir / "flobot_budget.png", results)
    meta = ppo.load_checkpoint(run_dir / "hasp_0.pt", expected_class="MetaPolicy")[0]
    game = hasp_vs_flobot_gif(run_dir / "hasp_vs_flobot.gif", meta, subs, cfg, csp_config["max_ticks"])
    print(text)
    outcome = {0: "HASP won", 1: "FloBot won", -1: "a draw"}[game["winner"]]
    print(f"GIF game: {outcome} after {game['ticks']} ticks")
    print(f"wrote {run_dir / 'tables.md'}, tsne.png, learning_curves.png, flobot_budget.png, hasp_vs_flobot.gif "
          f"in {run_dir}")


def main(argv: list[str] | None = None) -> int:
    return ppo.run_games(argv, {"rps": run_rps, "generals": run_generals}, "Tables and figures of the paper.")


if __name__ == "__main__":
    sys.exit(main())
