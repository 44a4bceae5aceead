"""Tables and figures of the paper, ours beside the paper's, from what the stages wrote.

    python plots.py --game rps        # after csp.py and hasp.py --game rps
    python plots.py --game generals   # after csp.py and hasp.py --game generals
    python plots.py                   # both games in turn, RPS first
    python plots.py ablation DIR      # an ablation: DIR/<arm>_s<seed>/ from csp.py --until csp_1 or bc

This script plays no game and runs no network: it reads the run directory's ``results.json``,
``manifest.json``, ``logs/*.csv`` and ``tsne_inputs.npz`` and writes

- RPS: ``tables.md`` (Table 1, Table 2 and the sub-policy chain, also printed), ``tsne.png``
  (t-SNE of the sub-policies' behaviour, section 4.2) and ``payoff.png`` (the payoff matrix
  the Nash mixture was solved on);
- generals: ``tables.md`` (the warm start, the CSP chain, Tables 3, 4 and 5, the win rates
  against FloBot, the FloBot budget curve when ``evaluate.py curve`` measured it, and each
  stage's training time), ``tsne.png``, ``learning_curves.png`` and ``flobot_budget.png``;
- an ablation directory: ``tables.md`` (one row per arm, mean +- sd over its seeds) and, for
  PPO ablations, ``curves.png`` (csp_1's training curves, the seeds' range shaded); for the
  learner benchmark, ``curves.png`` (win rate against samples and CPU minutes) and ``levers.png``
  (every arm scored at 1M samples, seed by seed).

Sub-policies are named as their files everywhere: RPS tables number them 1..n as the paper
does (sub-policy k = ``csp_{k-1}.pt``), generals tables and figures call them ``csp_i``.
"""
from __future__ import annotations

import csv
import dataclasses
import gzip
import hashlib
import io
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display needed
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import EngFormatter
from sklearn.manifold import TSNE

import evaluate
import nets
import options
import pipeline
import rps_env
from pipeline import PAPER_HASP, Run

# The paper's published numbers (sections 4.2 and 4.3), quoted for comparison only.
PAPER_TABLE1 = [0.32, 0.26, 0.35, 0.0, 0.07, 0.0, 0.0, 0.0, 0.0, 0.0]  # sub-policies 1..10
PAPER_TABLE2 = {  # win rate (%) against R P S repeat c c2 c3 c4, then min
    "HASP": [49, 47, 50, 49, 52, 54, 48, 48, 47],
    "Random": [42, 50, 45, 45, 51, 56, 48, 49, 42],
    "Self-Play run 1": [92, 20, 100, 70, 43, 20, 66, 60, 20],
    "Self-Play run 2": [75, 100, 10, 62, 39, 41, 77, 47, 10],
    "Self-Play run 3": [89, 13, 59, 53, 78, 45, 28, 51, 13],
}
PAPER_TABLE3 = {"trained vs. all": [-0.67, -0.87, -0.73], "best sub-policy": [-0.45, -0.73, -0.58]}
PAPER_TABLE4 = {  # reward [spread] against expand_left, expand_right, expand_more, FloBot, min
    "HASP": ["-0.63 [0.04]", "-0.44 [0.02]", "-0.33 [0.08]", "-0.23 [0.1]", "-0.63 [0.4]"],
    "Random-Ens": ["-0.64", "-0.46", "-0.36", "-0.22", "-0.64"],
    "Self-Play": ["-0.75 [0.11]", "-0.64 [0.11]", "-0.34 [0.04]", "-0.034 [0.05]", "-0.77 [0.08]"],
}
PAPER_TABLE5 = [0.14, 0.2, 0.18, 0.22, 0.12, 0.14]
PAPER_FLOBOT_WIN_RATE = 0.77


def markdown_table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


def signed(x: float, digits: int = 2) -> str:
    """x with its sign, never '-0.00' (a value that rounds to zero is shown as +0.00)."""
    return f"{0.0 if round(x, digits) == 0 else x:+.{digits}f}"


def save_figure(fig, path: Path, dpi: int = 120) -> None:
    """The figure as a PNG, written only if its bytes changed."""
    image = io.BytesIO()
    fig.savefig(image, format="png", dpi=dpi)
    plt.close(fig)
    nets.write_if_changed(path, image.getvalue())


def tsne_embedding(cache: Path, points: np.ndarray, perplexity: float, seed: int) -> np.ndarray:
    """The 2-D t-SNE embedding of points (n, D), kept in ``cache`` (JSON) with the SHA-256 of its inputs:
    t-SNE's floating point differs between CPUs, so an embedding is recomputed only when the points,
    perplexity or seed change, and a committed figure is redrawn byte for byte from the stored one."""
    inputs = hashlib.sha256(np.ascontiguousarray(points, dtype=np.float32).tobytes()
                            + f"{perplexity!r} {seed}".encode()).hexdigest()
    if cache.is_file():
        stored = pipeline.read_json(cache, "t-SNE embedding")
        if stored.get("inputs_sha256") == inputs:
            return np.array(stored["embedding"], dtype=np.float64)
    embedding = TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(points)
    pipeline.write_json(cache, dict(inputs_sha256=inputs, embedding=np.round(embedding, 4).tolist()))
    return np.round(embedding, 4)


def scatter_tsne(path: Path, points: np.ndarray, labels: list[str], title: str, perplexity: float, seed: int) -> None:
    """t-SNE of points (n, D) coloured and annotated by label, one legend entry per label; the
    embedding is stored beside the figure (``tsne_embedding``, PATH with .json)."""
    embedding = tsne_embedding(path.with_suffix(".json"), points, perplexity, seed)
    fig, ax = plt.subplots(figsize=(6, 5))
    names = list(dict.fromkeys(labels))
    colours = plt.get_cmap("tab10" if len(names) <= 10 else "tab20")
    for k, name in enumerate(names):
        e = embedding[np.array(labels) == name]
        ax.scatter(e[:, 0], e[:, 1], s=18, color=colours(k % colours.N), label=name)
        for x, y in e:
            ax.annotate(name, (x, y), fontsize=6, ha="center", va="bottom")
    ax.set_title(title, fontsize=8)
    ax.legend(title="sub-policy", fontsize=7, title_fontsize=7, loc="best")
    ax.set_xticks([]), ax.set_yticks([])
    fig.tight_layout()
    save_figure(fig, path, dpi=130)


# =========================================================================== iterated RPS


def rps_tables(results: dict) -> str:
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
    for i, sub in enumerate(results["sub_policies"]):
        nearest, distance = sub["nearest_scripted"]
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


def plot_payoff(path: Path, payoff: np.ndarray) -> None:
    n = len(payoff)
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    image = ax.imshow(payoff, cmap="RdBu", vmin=-1, vmax=1)
    for i in range(n):
        for j in range(n):
            ax.text(j, i, signed(payoff[i, j]), ha="center", va="center", fontsize=6)
    ax.set_xticks(range(n), [str(k + 1) for k in range(n)])
    ax.set_yticks(range(n), [str(k + 1) for k in range(n)])
    ax.set_xlabel("column sub-policy")
    ax.set_ylabel("row sub-policy")
    ax.set_title("Exact expected reward of row against column", fontsize=9)
    fig.colorbar(image)
    fig.tight_layout()
    save_figure(fig, path, dpi=130)


def run_rps(run: Run) -> None:
    cfg, results = run.cfg, run.results()
    if "sub_policies" not in results:
        raise FileNotFoundError(f"{run.path('results.json')} holds no HASP results; "
                                f"run python hasp.py --game rps first")
    text = rps_tables(results)
    nets.write_if_changed(run.path("tables.md"), text.encode())
    rng = np.random.default_rng(cfg.seed)
    tables = [rps_env.PolicyTable.from_json(s["policy_table"]) for s in results["sub_policies"]]
    points = np.vstack([behaviour_samples(t, cfg.tsne_points, cfg.tsne_games, rng) for t in tables])
    labels = [str(k + 1) for k in range(len(tables)) for _ in range(cfg.tsne_points)]
    scatter_tsne(run.path("tsne.png"), points, labels, f"t-SNE of the RPS sub-policies ({cfg.tsne_points} points "
                 f"each, {cfg.tsne_games} sampled moves per observation)", min(30.0, (len(points) - 1) / 3), cfg.seed)
    plot_payoff(run.path("payoff.png"), np.asarray(results["payoff"]))
    print(text)
    print(run.report("tables.md", "tsne.png", "payoff.png"))


# =========================================================================== generals.io


def score(result: dict) -> str:
    """A match result's score in percent with its 95% half-width."""
    return f"{100 * result['score']:.1f} +- {100 * result['score_ci']:.1f}"


def wdl(result: dict) -> str:
    return f"{result['wins']} / {result['draws']} / {result['losses']}"


def win_rate(result: dict) -> str:
    low, high = result["win_ci"]
    return f"{100 * result['win_rate']:.1f} ({100 * low:.1f}-{100 * high:.1f})"


def warm_start_tables(bc: dict) -> list[str]:
    """The FloBot clone: its accuracy and its games against FloBot and the random mover."""
    against = markdown_table(["BC agent against", "games", "W / D / L", "score % (95% CI)", "win rate % (95% CI)",
                              "reward (95% CI)"], [
        [name, r["games"], wdl(r), score(r), win_rate(r), f"{signed(r['mean_reward'])} +- {r['reward_ci']:.2f}"]
        for name, r in (("FloBot", bc["vs_flobot"]), ("random mover", bc["vs_random"]))])
    return ["### Behavioural cloning warm start",
            f"Held-out action accuracy {100 * bc['val_accuracy']:.1f}% on {bc['samples']:,} FloBot samples"
            + (f"; on {bc['imitation']['games']} FloBot-vs-FloBot games of unseen maps, FloBot's action "
               f"{100 * bc['imitation']['accuracy']:.1f}% of {bc['imitation']['samples']:,} states and its moves "
               f"{100 * bc['imitation']['move_accuracy']:.1f}% of {bc['imitation']['moves']:,}" if "imitation" in bc else "")
            + (f"; on {bc['imitation_vs_random']['games']} FloBot-vs-random games, FloBot's action "
               f"{100 * bc['imitation_vs_random']['accuracy']:.1f}% of {bc['imitation_vs_random']['samples']:,} states"
               if "imitation_vs_random" in bc else "")
            + ". Score = (wins + draws/2) / games.", against]


def chain_tables(chain: list[dict]) -> list[str]:
    """The CSP chain: each generation against the one it was trained against (with --csp-styles its
    style, with --csp-margin the samples it used)."""
    rows = [["score % vs its opponent (95% CI)"] + [score(g["vs_predecessor"]) for g in chain],
            ["W / D / L"] + [wdl(g["vs_predecessor"]) for g in chain],
            ["its start (BC) vs the same opponent"] + [score(g["start_vs_predecessor"]) for g in chain]]
    if all("vs_flobot" in g for g in chain):
        rows.append(["score % vs FloBot (never trained against)"] + [score(g["vs_flobot"]) for g in chain])
    if any("style" in g for g in chain):
        rows.append(["style (annealed bonus)"] + [g.get("style", "-") for g in chain])
    if any("milestones" in g for g in chain):
        rows.append(["PPO samples used"] + [f"{g['samples']:,}" for g in chain])
        rows.append(["milestone scores %"] + [" ".join(f"{100 * m['score']:.0f}" for m in g["milestones"]) or "-"
                                             for g in chain])
    return ["### Counter Self-Play: each generation against the one it was trained against",
            f"{chain[0]['vs_predecessor']['games']} games per generation, seats alternated.",
            markdown_table(["generation"] + [f"csp_{g['generation']}" for g in chain], rows)]


def phase1_tables(csp: dict) -> list[str]:
    """The CSP chain and the held-out agents' land."""
    land = markdown_table(["agent", "left", "right", "top", "bottom"], [
        [name] + [f"{100 * shares[half]:.1f}%" for half in ("left", "right", "top", "bottom")]
        for name, shares in csp["heldout_land"].items()])
    return [*chain_tables(csp["chain"]),
            "### Held-out agents: share of their land in each half of the board",
            "Over every tick of self-play games (the agent in both seats).", land]


def diversity_table(diversity: dict) -> str:
    """evaluate.pool_diversity's measures beside the criteria a pool must meet before HASP is trained over it."""
    c, met = evaluate.POOL_CRITERIA, diversity["criteria"]
    nash = ", ".join(f"{n} {w:.2f}" for n, w in zip(diversity["members"], diversity["nash"]) if w >= evaluate.NASH_SUPPORT)
    yes = lambda ok: "met" if ok else "not met"  # noqa: E731
    return markdown_table(["measure", "value", "criterion", ""], [
        ["dominant members (>= 50% against every other)", ", ".join(diversity["dominant"]) or "none", "none",
         yes(met["no_dominant"])],
        ["Nash mixture", nash, f"weight >= {c['nash_weight']} on >= {c['nash_members']} members",
         yes(met["nash_spread"])],
        ["effective diversity p^T [A]+ p", f"{diversity['effective_diversity']:.3f}", "> 0", ""],
        ["best-response gain, worst case (points)", f"{diversity['gain']:.1f} over {diversity['best_single']}",
         f">= {c['gain_points']:.0f}", yes(met["gain"])],
        ["best-response gain, mean over opponents (points)",
         f"{diversity['gain_mean']:.1f} over {diversity['best_single_mean']}", "", ""],
        [f"3-cycles with every edge >= {100 * c['cycle_score']:.0f}%",
         "; ".join(" > ".join([*cycle, cycle[0]]) for cycle in diversity["cycles"]) or "none", "at least one",
         yes(met["cycle"])]])


def style_table(style: dict) -> str:
    """evaluate.style_stats of each agent, in self-play."""
    return markdown_table(["agent", "left", "right", "top", "bottom", "cities held", "first contact tick",
                           "games with contact"], [
        [name] + [f"{100 * s['land'][half]:.1f}%" for half in ("left", "right", "top", "bottom")]
        + [f"{s['cities']:.2f}", f"{s['first_contact']:.0f}" if s["contact_share"] else "-", f"{100 * s['contact_share']:.0f}%"]
        for name, s in style.items()])


def pool_tables(name: str, pool: dict) -> list[str]:
    """A pool measured by hasp.py pool: its score matrix, its diversity and, if measured, its members' styles."""
    score = np.asarray(pool["score"])
    out = [f"### Pool `{name}`: its members against each other",
           f"{pool['games']} games per pair on the maps of seed {pool['seed']}, seats alternated "
           f"(`python hasp.py pool`).", *payoff_table((2 * score - 1).tolist(), pool["members"])[2:],
           diversity_table(evaluate.pool_diversity(score, pool["members"]))]
    if "style" in pool:
        out += ["How each plays, in self-play games on the evaluation maps (the agent in both seats): the share "
                "of its land in each half, the cities a seat holds (mean over ticks), the first tick the two "
                "lands touch (mean over the games where they do).", style_table(pool["style"])]
    return out


def phase2_tables(csp: dict, hasp: dict) -> list[str]:
    table3 = csp["table3"]
    t3 = markdown_table(["reward against", "csp_1", "csp_2", "csp_3"], [
        ["trained vs. all (paper)"] + PAPER_TABLE3["trained vs. all"],
        ["trained vs. all (ours)"] + [signed(table3[j]["trained_vs_all"]) for j in "123"],
        ["best sub-policy (paper)"] + PAPER_TABLE3["best sub-policy"],
        ["best sub-policy (ours)"] + [f"{signed(table3[j]['best_subpolicy'])} (csp_{table3[j]['best_subpolicy_index']})"
                                      for j in "123"]])
    table4 = hasp["table4"]
    opponents = [o for o in table4["HASP"] if o != "min"]
    methods = [m for m in ("HASP", PAPER_HASP, "Random-Ens", "Self-Play") if m in table4]
    rows = []
    for m in methods:  # the paper's row, then ours; the paper's HASP settings made on our parts beside ours
        cells = [signed(table4[m][o]["reward"]) + (f" [{table4[m][o]['reward_spread']:.2f}]" if table4[m][o]["seeds"] > 1
                                                   else "") for o in opponents + ["min"]]
        rows += ([[f"{m} (paper)"] + PAPER_TABLE4[m]] if m in PAPER_TABLE4 else []) + [[f"{m} (ours)"] + cells]
    t4 = markdown_table(["reward achieved"] + opponents + ["min"], rows)
    wins = markdown_table(["win rate % (95% CI)"] + opponents,
                          [[m] + [win_rate(table4[m][o]) for o in opponents] for m in methods])
    freq = hasp["table5"]["expand_left"]
    t5 = markdown_table(["sub-policy"] + [f"csp_{i}" for i in range(len(freq))],
                        [["ours"] + [f"{p:.2f}" for p in freq]])
    flo = table4["HASP"]["FloBot"]
    references = reference_tables(hasp, opponents) if "references" in hasp else []
    return ["### Table 3: reward of an agent trained against csp_1-3 together, and of the best sub-policy",
            "Reward = the paper's (+1 win, -1 loss, -0.005 per other tick), mean over games; the paper's columns "
            "are its sub-policies 1-3.", t3,
            "### Table 4: reward against the held-out agents and FloBot",
            f"Mean reward per game, [spread] = standard deviation over training seeds (Random-Ens has none); "
            f"{flo['games_per_agent']} games "
            "per agent and opponent, seats alternated, the same seeded maps for every agent.", t4,
            "Win rates, pooled over seeds, with 95% Wilson intervals:", wins,
            f"**HASP against FloBot: {100 * flo['win_rate']:.1f}% wins (95% CI {100 * flo['win_ci'][0]:.1f}-"
            f"{100 * flo['win_ci'][1]:.1f}%, {flo['games']} games); paper: {100 * PAPER_FLOBOT_WIN_RATE:.0f}%.**",
            *references,
            "### Table 5: how often HASP picks each sub-policy against `expand_left`",
            "Share of ticks, mean over HASP seeds. The paper's six sub-policies: "
            + " ".join(f"{p:.2f}" for p in PAPER_TABLE5) + ".", t5]


def reference_tables(hasp: dict, opponents: list[str]) -> list[str]:
    """Table 4's reference rows (hasp.py --references): each sub-policy alone, the best of them per
    opponent (a perfect per-game pick), Random-Ens with one pick per game, and the LP route."""
    refs, best = hasp["references"], hasp["best_sub_policy"]
    rows = [[name] + [f"{signed(r[o]['reward'])} ({100 * r[o]['win_rate']:.0f}%)" for o in opponents]
            + [signed(r["min"]["reward"])] for name, r in refs.items()]
    rows.append(["best sub-policy per opponent"] + [f"{signed(best[o]['reward'])} ({best[o]['agent']})"
                                                    for o in opponents] + [signed(best["min"]["reward"])])
    games = next(iter(refs.values()))[opponents[0]]["games"]
    nash = hasp["nash_choices"][opponents[0]]
    return ["### Table 4's reference rows",
            f"Mean reward (win rate) per opponent, {games} games per cell on the same maps as Table 4. HASP-Nash: "
            "the Nash mixture of the sub-policies' empirical payoff matrix (the paper's LP route), one sub-policy "
            "drawn per game: " + " ".join(f"{p:.2f}" for p in nash) + " of the ticks against "
            f"`{opponents[0]}`." + nash_selfplay_note(hasp), markdown_table(["reward (win rate)"] + opponents + ["min"], rows),
            *(sub_policy_pool(hasp["sub_policy_payoff"], list(refs)[:len(hasp["sub_policy_payoff"])])
              if "sub_policy_payoff" in hasp else [])]


def sub_policy_pool(payoff: list[list[float]], names: list[str]) -> list[str]:
    """The sub-policies' payoff matrix and their diversity as a pool (evaluate.pool_diversity)."""
    diversity = evaluate.pool_diversity((np.asarray(payoff) + 1) / 2, names)
    return [*payoff_table(payoff, names), "The sub-policies as a pool, against the criteria a pool must meet "
            "before HASP is trained over it:", diversity_table(diversity)]


def nash_selfplay_note(hasp: dict) -> str:
    """The LP route's variant with the self-play seeds among its candidates: its mixture, and how
    each self-play seed scores against the sub-policies."""
    if "nash_selfplay" not in hasp:
        return ""
    members, payoff = hasp["nash_selfplay"]["members"], 50.0 * (np.asarray(hasp["nash_selfplay"]["payoff"]) + 1.0)
    n_subs = len(hasp["sub_policy_payoff"])
    mixture = ", ".join(f"{name} {w:.2f}" for name, w in zip(members, hasp["nash_selfplay"]["mixture"]) if w > 0.005)
    scores = "; ".join(f"{members[i]} {', '.join(f'{v:.1f}' for v in payoff[i, :n_subs])}"
                       for i in range(n_subs, len(members)))
    return (f" HASP-Nash with Self-Play: the same LP over the sub-policies and the self-play seeds, its mixture "
            f"{mixture}; score % of each self-play seed against {members[0]}-{members[n_subs - 1]}: {scores}.")


def payoff_table(payoff: list[list[float]], names: list[str]) -> list[str]:
    """The sub-policies against each other (the LP route's payoff matrix, as score % of the row
    against the column; a sub-policy against itself 50% by symmetry), the best response to each,
    and what it gains over the single sub-policy that does best against all of them: what a
    high-level policy facing the pool could gain by telling its opponents apart."""
    score = 50.0 * (np.asarray(payoff) + 1.0)
    best_row = int(np.argmax(score.mean(axis=1)))
    rows = [[name] + [f"{v:.1f}" if i != j else "-" for j, v in enumerate(score[i])] + [f"{score[i].mean():.1f}"]
            for i, name in enumerate(names)]
    responses = score.argmax(axis=0)
    rows.append(["best response"] + [f"{names[i]} {score[i, j]:.1f}" for j, i in enumerate(responses)] + ["-"])
    gains = score.max(axis=0) - score[best_row]
    rows.append([f"its gain over {names[best_row]}"] + [f"{g:.1f}" for g in gains] + [f"{gains.mean():.1f}"])
    return ["### The sub-policies against each other",
            "Score % of the row against the column (the payoff matrix of the LP route, on the same maps); the "
            f"last column the mean over all columns. {names[best_row]} does best against the pool; a selector "
            "that always knew which sub-policy it faced, and played the best response, would score "
            f"{gains.mean():.1f} points more than {names[best_row]} alone, on average over them.",
            markdown_table(["row vs column"] + names + ["mean"], rows)]


def curve_and_times(results: dict, manifest: dict) -> list[str]:
    out = []
    if "budget_curve" in results:
        out += ["### Strength against FloBot as a function of training budget",
                "The BC warm start, then the self-play baseline (seed 0) after each round (`evaluate.py curve`); "
                f"rounds past the baseline's {results['hasp']['selfplay_samples']:,} samples come from "
                "`csp.py --curve-rounds`.",
                markdown_table(["policy", "PPO samples", "W / D / L", "score % (95% CI)", "win rate % (95% CI)"], [
                    [p["policy"], f"{p['samples']:,}", wdl(p), score(p), win_rate(p)]
                    for p in results["budget_curve"]])]
    stages = {name: r for name, r in manifest["stages"].items() if r.get("seconds")}
    out += ["### Training time of each stage",
            "As each stage's checkpoint recorded it, on the machine that trained it.",
            markdown_table(["stage", "minutes", "PPO samples"],
                           [[name + (f" (borrowed: {r['copied_from']})" if "copied_from" in r else ""),
                             f"{r['seconds'] / 60:.1f}", f"{r.get('samples', 0):,}"] for name, r in stages.items()])]
    return out


def find_log(path: Path) -> Path | None:
    """A training log ``logs/<name>.csv``, or its gzip ``<name>.csv.gz`` (how the long logs of
    finished benchmark runs are stored); None if neither exists."""
    return next((p for p in (path, path.with_name(path.name + ".gz")) if p.is_file()), None)


def read_log(path: Path) -> dict[str, np.ndarray]:
    """The columns of a training log (or of its gzip, see find_log) as float arrays."""
    found = find_log(path)
    if found is None:
        raise FileNotFoundError(f"no training log {path} (nor {path.name}.gz)")
    with (gzip.open(found, "rt") if found.suffix == ".gz" else open(found)) as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def smooth(y: np.ndarray, window: int = 5) -> np.ndarray:
    """Centred moving average (shorter at the ends); NaNs (iterations with no finished game) skipped."""
    out = np.empty_like(y)
    for i in range(len(y)):
        part = y[max(0, i - window // 2): i + window // 2 + 1]
        out[i] = np.nanmean(part) if np.isfinite(part).any() else np.nan
    return out


def plot_learning_curves(path: Path, run: Run, subs: list[str]) -> None:
    """Training score against the frozen predecessor and mean true return per PPO iteration, smoothed."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for i, sub in enumerate(subs[1:], start=1):
        log = run.path(f"logs/{Path(sub).stem}.csv")
        if not find_log(log):
            continue
        data = read_log(log)
        axes[0].plot(data["samples"], 100 * smooth(data["win_rate"]), label=f"csp_{i} vs csp_{i - 1}")
        axes[1].plot(data["samples"], smooth(data["mean_return"]), label=f"csp_{i}")
    axes[0].set_ylabel("score in training games, % (wins + draws/2)")
    axes[0].axhline(50, color="grey", linewidth=0.8, linestyle=":")
    axes[1].set_ylabel("mean game result in training (+1 win, -1 loss, 0 draw)")
    save_sample_axes(fig, axes, path, "Counter Self-Play generations on 12x12 generals (moving average over 5 "
                                      "iterations)")


def save_sample_axes(fig, axes, path: Path, title: str) -> None:
    """Finish and save a figure whose axes plot something against PPO training samples."""
    for ax in axes:
        ax.set_xlabel("PPO training samples")
        ax.xaxis.set_major_formatter(EngFormatter())
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def plot_flobot_budget(path: Path, results: dict) -> None:
    """Win rate against FloBot (95% Wilson) against PPO training samples: the BC warm start, the
    self-play baseline after each round, and HASP (all its sub-policies' samples plus its own),
    beside the paper's 77%."""
    curve, hasp = results["budget_curve"], results["hasp"]
    samples = np.array([p["samples"] for p in curve], dtype=np.float64)
    rate = np.array([p["win_rate"] for p in curve])
    ci = np.array([p["win_ci"] for p in curve]).T
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.errorbar(samples, 100 * rate, yerr=100 * np.abs(ci - rate), marker="o", capsize=3,
                label=f"BC, then self-play seed 0 after each round ({curve[0]['games']} games each)")
    flo = hasp["table4"]["HASP"]["FloBot"]
    ax.errorbar([hasp["hasp_total_samples"]], [100 * flo["win_rate"]],
                yerr=100 * np.abs(np.array(flo["win_ci"])[:, None] - flo["win_rate"]), marker="s", color="tab:red",
                capsize=3, linestyle="none", label=f"HASP ({flo['games']} games)")
    ax.axhline(100 * PAPER_FLOBOT_WIN_RATE, color="grey", linestyle="--", label="paper: HASP wins 77%")
    ax.axvline(hasp["selfplay_samples"], color="tab:green", linestyle=":", label="self-play baseline's budget")
    ax.set_xlabel("PPO training samples")
    ax.xaxis.set_major_formatter(EngFormatter())
    ax.set_ylabel("win rate against FloBot, % (95% Wilson)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Win rate against FloBot as a function of training budget", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def run_generals(run: Run) -> None:
    results = run.results()
    if "csp" not in results:
        raise FileNotFoundError(f"{run.path('results.json')} has no csp results; run python csp.py --game generals first")
    pools = [t for name, pool in results.get("pool", {}).items() for t in pool_tables(name, pool)]
    if list(results["csp"]) == ["bc"] or ("hasp" not in results and pools):
        # a warm-start run (csp.py --until bc), or a pool pilot (csp.py --only csp, then hasp.py pool): its tables only
        chain = chain_tables(results["csp"]["chain"]) if "chain" in results["csp"] else []
        text = "\n\n".join(warm_start_tables(results["csp"]["bc"]) + chain + pools
                           + curve_and_times(results, run.manifest)) + "\n"
        nets.write_if_changed(run.path("tables.md"), text.encode())
        print(text)
        print(f"{run.report('tables.md')} (a run without HASP: no figures)")
        return
    missing = {name: section.results for name, section in pipeline.GENERALS_SECTIONS.items()
               if section.results is not None and section.results not in results["csp"]}
    if missing:
        raise FileNotFoundError(f"{run.path('results.json')} has no {', '.join(missing.values())} results; run python "
                                f"csp.py --game generals (or --only {','.join(missing)}) first")
    if "hasp" not in results:
        raise FileNotFoundError(f"{run.path('results.json')} has no hasp results; run python hasp.py --game generals first")
    text = "\n\n".join(warm_start_tables(results["csp"]["bc"]) + phase1_tables(results["csp"])
                       + phase2_tables(results["csp"], results["hasp"]) + pools + curve_and_times(results, run.manifest)) + "\n"
    nets.write_if_changed(run.path("tables.md"), text.encode())
    data = np.load(run.path("tsne_inputs.npz"))
    points, names = data["points"].astype(np.float32), [str(n) for n in data["labels"]]
    n_subs, n_points = points.shape[:2]
    labels = [n for n in names for _ in range(n_points)]
    scatter_tsne(run.path("tsne.png"), points.reshape(n_subs * n_points, -1), labels,
                 f"t-SNE of the generals sub-policies ({n_points} points each: action distributions on a group of "
                 f"probe states)", min(10.0, (n_subs * n_points - 1) / 3), run.cfg.seed)
    plot_learning_curves(run.path("learning_curves.png"), run, run.members("sub_policies", "csp.py"))
    written = ["tables.md", "tsne.png", "learning_curves.png"]
    if "budget_curve" in results:
        plot_flobot_budget(run.path("flobot_budget.png"), results)
        written.append("flobot_budget.png")
    print(text)
    print(run.report(*written))


# =========================================================================== PPO ablations

def read_ablation(root: Path) -> dict[str, list[dict]]:
    """The runs of an ablation directory, by arm: each subdirectory ``<arm>_s<k>`` is one run,
    either ``csp.py --until csp_1 --ppo-seed k`` (csp_0, then csp_1 against the frozen csp_0) or
    ``csp.py --until bc`` (a warm start)."""
    arms: dict[str, list[dict]] = {}
    for d in sorted(p for p in root.iterdir() if (p / "manifest.json").is_file()):
        arm, sep, seed = d.name.rpartition("_s")
        results = pipeline.read_json(d / "results.json", "results file") if (d / "results.json").is_file() else {}
        csp, manifest = results.get("csp", {}), pipeline.read_json(d / "manifest.json", "run manifest")
        if not sep or not seed.isdigit() or "bc" not in csp:
            continue  # not an ablation run, or not finished
        run = dict(seed=int(seed), key=manifest["stages"]["bc"]["key"], bc=csp["bc"],
                   bc_seconds=manifest["stages"]["bc"].get("seconds", float("nan")))
        if "chain" in csp:
            if not find_log(d / "logs/csp_1.csv"):
                continue
            run.update(generation=csp["chain"][0], log=read_log(d / "logs/csp_1.csv"),
                       seconds=manifest["stages"]["csp_1"]["seconds"], key=manifest["stages"]["csp_1"]["key"])
        arms.setdefault(arm, []).append(run)
    if not arms:
        raise FileNotFoundError(f"{root} holds no finished ablation run (<arm>_s<seed>/ from csp.py --until "
                                f"csp_1 or --until bc)")
    return arms


def arm_flags(arms: dict[str, list[dict]]) -> dict[str, str]:
    """Per arm, the settings its stage was trained with (the manifest's stage key) that differ
    from the arm named default, or, without one, from the other arms (seeds aside)."""
    # a field added after an arm ran is at the value it had then (its ``before``)
    keys = {arm: {**options.later_values(pipeline.GeneralsConfig), **runs[0]["key"]} for arm, runs in arms.items()}
    names = [k for k in dict.fromkeys(k for key in keys.values() for k in key) if k not in ("ppo_seed", "seed_policy")]
    if "default" in keys:
        base = keys["default"]
        return {arm: ", ".join(f"{k}={key.get(k)}" for k in names if key.get(k) != base.get(k)) or "-"
                for arm, key in keys.items()}
    varying = [k for k in names if len({repr(key.get(k)) for key in keys.values()}) > 1]
    return {arm: ", ".join(f"{k}={key.get(k)}" for k in varying) or "-" for arm, key in keys.items()}


def mean_sd(values: list[float], digits: int = 1, scale: float = 100.0) -> str:
    v = scale * np.array(values, dtype=np.float64)
    return f"{v.mean():.{digits}f}" + (f" +- {v.std(ddof=1):.{digits}f}" if len(v) > 1 else "")


def last_mean(values: np.ndarray, n: int = 10) -> float:
    """Mean of the finite values among the last ``n`` (NaN: iterations in which no game ended)."""
    tail = values[-n:][np.isfinite(values[-n:])]
    return float(tail.mean()) if tail.size else float("nan")


def ablation_table(arms: dict[str, list[dict]]) -> str:
    """One row per arm: the settings that tell it apart from the default arm, csp_1's score against csp_0 per seed and
    its mean +- sd over seeds, where it started (BC against csp_0), its score against FloBot,
    the training score and critic quality of its last 10 iterations, and its speed."""
    flags = arm_flags(arms)
    rows = []
    for arm, runs in arms.items():
        runs = sorted(runs, key=lambda r: r["seed"])
        g = [r["generation"] for r in runs]
        flo = [x["vs_flobot"]["score"] for x in g if "vs_flobot" in x]
        rows.append([arm, flags[arm], len(runs),
                     " / ".join(f"{100 * x['vs_predecessor']['score']:.1f}" for x in g),
                     mean_sd([x["vs_predecessor"]["score"] for x in g]),
                     mean_sd([x["start_vs_predecessor"]["score"] for x in g]),
                     mean_sd(flo) if len(flo) == len(g) else "-",
                     mean_sd([last_mean(r["log"]["win_rate"]) for r in runs]),
                     mean_sd([last_mean(r["log"]["explained_var"]) for r in runs], 2, 1.0),
                     f"{np.median(np.concatenate([r['log']['samples_per_s'][1:] for r in runs])):,.0f}",
                     f"{np.mean([r['seconds'] for r in runs]) / 60:.1f}"])
    games = g[0]["vs_predecessor"]["games"]
    return markdown_table(
        ["arm", "flags", "seeds", f"csp_1 vs csp_0, score % per seed ({games} games)", "mean +- sd",
         "BC vs csp_0", "csp_1 vs FloBot", "training score, last 10 it.", "critic expl. var, last 10 it.",
         "samples/s", "csp_1 minutes"], rows)


def plot_ablation(path: Path, arms: dict[str, list[dict]]) -> None:
    """csp_1's training score against the frozen csp_0 and its critic's explained variance per
    iteration: the mean over seeds of each arm (moving average over 5), the seeds' range shaded."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for arm, runs in arms.items():
        n = min(len(r["log"]["samples"]) for r in runs)
        x = runs[0]["log"]["samples"][:n]
        for ax, key, scale in ((axes[0], "win_rate", 100), (axes[1], "explained_var", 1)):
            ys = np.array([scale * smooth(r["log"][key][:n]) for r in runs])
            line, = ax.plot(x, ys.mean(axis=0), label=f"{arm} ({len(runs)} seed{'s' if len(runs) > 1 else ''})")
            ax.fill_between(x, ys.min(axis=0), ys.max(axis=0), color=line.get_color(), alpha=0.15)
    axes[0].set_ylabel("csp_1's score in training games vs csp_0, %")
    axes[0].axhline(50, color="grey", linewidth=0.8, linestyle=":")
    axes[1].set_ylabel("critic's explained variance")
    save_sample_axes(fig, axes, path, "PPO levers: csp_1 trained from BC against the frozen csp_0 (mean over seeds, "
                                      "range shaded)")


def warm_start_ablation_table(arms: dict[str, list[dict]]) -> str:
    """One row per warm-start arm (mean over its seeds): demonstrations, accuracy on held-out
    samples, on unseen FloBot-vs-FloBot and FloBot-vs-random games, score against FloBot, and the
    stage's wall time (demonstrations, cloning and DAgger)."""
    flags, rows = arm_flags(arms), []
    for arm, runs in arms.items():
        bc = [r["bc"] for r in runs]

        def mean(get, digits=1, scale=100.0):
            values = [get(b) for b in bc if get(b) is not None]
            return mean_sd(values, digits, scale) if len(values) == len(bc) else "-"
        rows.append([arm, flags[arm], len(runs), f"{np.mean([b['samples'] for b in bc]):,.0f}",
                     mean(lambda b: b["val_accuracy"]),
                     mean(lambda b: b.get("imitation", {}).get("accuracy")),
                     mean(lambda b: b.get("imitation", {}).get("move_accuracy")),
                     mean(lambda b: b.get("imitation_vs_random", {}).get("accuracy")),
                     mean(lambda b: b["vs_flobot"]["score"]),
                     f"{np.mean([r['bc_seconds'] for r in runs]) / 60:.1f}"])
    games = bc[0]["vs_flobot"]["games"]
    return markdown_table(["arm", "flags", "seeds", "FloBot samples", "held-out accuracy %",
                           "unseen FloBot-vs-FloBot %", "on FloBot's moves %", "unseen FloBot-vs-random %",
                           f"score % vs FloBot ({games} games)", "warm start minutes"], rows)


# =========================================================================== the learner benchmark

def read_learner_runs(root: Path) -> dict[str, list[dict]]:
    """The finished runs of ``learner.py`` under ``root``, by arm: each subdirectory ``<arm>_s<k>`` with a
    learner.json (its scores at the milestones, and its ``final`` point) and logs/train.csv."""
    arms: dict[str, list[dict]] = {}
    for d in sorted(p for p in root.iterdir() if (p / "learner.json").is_file()):
        arm, sep, seed = d.name.rpartition("_s")
        record = pipeline.read_json(d / "learner.json", "learner record")
        if not sep or not seed.isdigit() or "final" not in record or not find_log(d / "logs/train.csv"):
            continue  # not a learner run, or still training
        # samples per iteration: every game's learner seats (both in self-play, learner.SELF_PLAY_SEATS)
        seats = 2 if record["key"].get("opponent") == "self" else 1
        batch = record["key"]["n_envs"] * record["key"]["n_steps"] * seats
        marks = [float(x) for x in record["config"]["eval_samples"].split(",") if x.strip()]
        for p in record["points"]:  # which milestone of --eval-samples a point was scored at (None: not one)
            p["sample_mark"] = next((m for m in marks if p["samples"] - batch < m <= p["samples"]), None)
            # points from before they recorded it: an explicit --compile (on) in the config
            p.setdefault("compiled", record["config"].get("compile") in (True, "on"))
        arms.setdefault(arm, []).append(dict(seed=int(seed), key=record["key"], points=record["points"],
                                             log=read_log(d / "logs/train.csv")))
    return arms


def scored_against(arms: dict[str, list[dict]]) -> str:
    """Whom the runs were scored against (``--eval-opponent``): FloBot, a checkpoint's name, or each arm's own."""
    specs = {r["key"].get("eval_opponent", "flobot") for runs in arms.values() for r in runs}
    if len(specs) > 1:
        return "each arm's --eval-opponent (its flags)"
    spec = specs.pop()
    return "FloBot" if spec == "flobot" else Path(spec.removeprefix("greedy:")).stem if spec.endswith(".pt") else spec


def win_at(run: dict, samples: int | None = None, minutes: float | None = None) -> float | None:
    """A run's win rate against its --eval-opponent at a milestone of --eval-samples, or of --eval-minutes
    (None: not reached)."""
    for p in run["points"]:
        if (samples is not None and p["sample_mark"] == samples) or (minutes is not None and p["minute_mark"] == minutes):
            return p["win_rate"]
    return None


def mean_if_all(values: list) -> str:
    return mean_sd(values) if values and all(v is not None for v in values) else "-"


def which_seeds(runs: list[dict], label: str, ran_so) -> str:
    """``"; label"`` when every run's points all ``ran_so(point)``, ``"; label: seeds 1 2"`` when only
    some runs' did, ``""`` when none did."""
    seeds = [str(r["seed"]) for r in runs if all(ran_so(p) for p in r["points"])]
    if not seeds:
        return ""
    if len(seeds) == len(runs):
        return f"; {label}"
    return f"; {label}: seed{'s' if len(seeds) > 1 else ''} {' '.join(seeds)}"


def learner_table(arms: dict[str, list[dict]]) -> str:
    """One row per arm: the flags that tell it apart from the default arm, its seeds, the win rate
    against FloBot (mean +- sd over seeds) at each sample and CPU-minute milestone all its seeds
    reached, the last point's samples and CPU minutes, and the training speed."""
    # a key without --samples (a constant learning rate: the budget is not part of what the run is) reads None
    flags = {arm: ", ".join(part for part in text.split(", ") if not part.endswith("=None")) or "-"
             for arm, text in arm_flags(arms).items()}
    marks = sorted({p["sample_mark"] for runs in arms.values() for r in runs for p in r["points"]
                    if p["sample_mark"] is not None})
    # the sample milestones that every run of some arm reached, then the CPU-minute milestones
    shared = [m for m in marks if any(all(win_at(r, samples=m) is not None for r in runs) for runs in arms.values())]
    minute_marks = sorted({p["minute_mark"] for runs in arms.values() for r in runs for p in r["points"]
                           if p["minute_mark"] is not None})
    rows = []
    for arm, runs in arms.items():
        runs = sorted(runs, key=lambda r: r["seed"])
        last = [r["points"][-1] for r in runs]
        speed = np.concatenate([r["log"]["samples"][-1:] / r["log"]["cpu_seconds"][-1:] for r in runs])
        # --compile and the precision are how a run ran, not what it is (not in the key): said beside the flags
        how = (which_seeds(runs, "compiled", lambda p: p.get("compiled"))
               + which_seeds(runs, "fp32", lambda p: p.get("precision") == "fp32"))
        rows.append([arm, flags[arm] + how, " ".join(str(r["seed"]) for r in runs)]
                    + [mean_if_all([win_at(r, samples=m) for r in runs]) for m in shared]
                    + [mean_if_all([win_at(r, minutes=m) for r in runs]) for m in minute_marks]
                    + [" / ".join(f"{100 * p['win_rate']:.1f}" for p in last),
                       f"{np.mean([p['samples'] for p in last]) / 1e6:.2f}M",
                       f"{np.mean([p['cpu_seconds'] for p in last]) / 60:.1f}", f"{speed.mean():,.0f}"])
    return markdown_table(["arm", "flags", "seeds"] + [f"{m / 1e6:.2f}M samples" for m in shared]
                          + [f"{m:g} CPU min" for m in minute_marks]
                          + ["last point, per seed", "its samples", "its CPU min", "samples per CPU s"], rows)


def plot_learner(path: Path, arms: dict[str, list[dict]]) -> None:
    """Win rate against the evaluation opponent (``scored_against``) at the scored points, against training
    samples and against training CPU minutes: each seed's points, the arm's mean over seeds where all of
    them were scored."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for arm, runs in arms.items():
        color = None
        for r in runs:
            pts = r["points"]
            for ax, x in ((axes[0], [p["samples"] for p in pts]), (axes[1], [p["cpu_seconds"] / 60 for p in pts])):
                line, = ax.plot(x, [100 * p["win_rate"] for p in pts], marker="o", markersize=3, linewidth=0.8,
                                alpha=0.5, color=color, label=f"{arm} ({len(runs)} seed{'s' if len(runs) > 1 else ''})"
                                if r is runs[0] and ax is axes[0] else None)
                color = line.get_color()
    axes[0].set_xlabel("PPO training samples")
    axes[0].xaxis.set_major_formatter(EngFormatter())
    axes[1].set_xlabel("training CPU minutes (one process, evaluations excluded)")
    against = scored_against(arms)
    for ax in axes:
        ax.set_ylabel(f"wins against {against}, % (unseen maps)")
        if against == "FloBot":
            ax.axhline(65, color="grey", linewidth=0.8, linestyle=":", label="the benchmark's goal: 65% within an hour")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"The learner benchmark: PPO from a checkpoint, scored against {against} (a diagnostic; "
                 "each line one seed)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def plot_levers(path: Path, arms: dict[str, list[dict]], samples: int = 1_000_000,
                reference: str = "e1mb8_anneal") -> bool:
    """Every arm whose seeds were all scored at ``samples``: each seed's win rate against the evaluation
    opponent (dots) and their mean (a bar), sorted by the mean, with the ``reference`` arm's mean as a line.
    -> False, writing nothing, when no arm was scored there."""
    scored = {arm: [win_at(r, samples=samples) for r in runs] for arm, runs in arms.items()}
    scored = sorted(((arm, [100 * w for w in wins]) for arm, wins in scored.items() if None not in wins),
                    key=lambda item: np.mean(item[1]))
    if not scored:
        return False
    fig, ax = plt.subplots(figsize=(8, 0.32 * len(scored) + 1.4))
    for row, (arm, wins) in enumerate(scored):
        ax.plot(wins, [row] * len(wins), "o", color="tab:blue", alpha=0.6, markersize=4)
        ax.plot([np.mean(wins)], [row], "|", color="black", markersize=12, markeredgewidth=2)
        if arm == reference:
            ax.axvline(np.mean(wins), color="grey", linestyle=":", linewidth=1)
    ax.set_yticks(range(len(scored)), [f"{arm} ({len(wins)})" for arm, wins in scored], fontsize=7)
    ax.set_xlabel(f"wins against {scored_against(arms)} after {samples / 1e6:g}M samples, % (unseen maps; "
                  "dots: seeds, bar: mean)")
    ax.grid(axis="x", alpha=0.3)
    ax.set_title(f"The learner benchmark's arms at {samples / 1e6:g}M samples (dotted: {reference})", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)
    return True


def read_hasp_bench(root: Path) -> dict[str, list[dict]]:
    """The finished runs of ``hasp.py bench`` under ``root``, by arm: each subdirectory ``<arm>_s<k>``
    with a bench.json holding its ``final`` point."""
    arms: dict[str, list[dict]] = {}
    for d in sorted(p for p in root.iterdir() if (p / "bench.json").is_file()):
        arm, sep, seed = d.name.rpartition("_s")
        record = pipeline.read_json(d / "bench.json", "HASP benchmark record")
        if sep and seed.isdigit() and "final" in record:
            key = {**options.later_values(pipeline.HASPBenchConfig), **{k: v for k, v in record["key"].items()
                                                 if k not in ("seed", "sub_policy_sha256")}}
            arms.setdefault(arm, []).append(dict(seed=int(seed), key=key, points=record["points"],
                                                 final=record["final"]))
    return arms


def picks_spread(point: dict) -> float:
    """How much HASP's picks depend on the opponent: the largest difference, over sub-policies, between
    the shares of ticks it gave one sub-policy against two opponents (0: the same picks against all)."""
    shares = np.array([r["choices"] for r in point["against"].values()])
    return float((shares.max(axis=0) - shares.min(axis=0)).max())


def hasp_bench_table(arms: dict[str, list[dict]]) -> str:
    """One row per arm: what sets it apart, its final budget, win rate and reward against each
    opponent and the min reward over them (mean +- sd over seeds), how far its picks depend on the
    opponent, and its training CPU minutes."""
    later = options.later_values(pipeline.HASPBenchConfig)   # settings added later: an arm made before has their old value
    keys = {arm: {**runs[0]["key"], **{k: v for k, v in later.items() if k not in runs[0]["key"]}}
            for arm, runs in arms.items()}
    defaults = dataclasses.asdict(pipeline.HASPBenchConfig())
    opponents = list(next(iter(arms.values()))[0]["final"]["against"])
    rows = []
    for arm, runs in arms.items():
        finals = [r["final"] for r in sorted(runs, key=lambda r: r["seed"])]
        # what sets the arm apart: its settings that are not the benchmark's defaults (its budget has a column)
        named = [k for k, v in keys[arm].items() if k in defaults and k not in ("samples", "sub_run")
                 and v != defaults[k]]
        rows.append([arm, ", ".join(f"{k}={keys[arm][k]}" for k in named) or "-", len(runs),
                     f"{finals[0]['ticks'] / 1e6:.2f}M"]
                    + [f"{mean_sd([f['against'][o]['win_rate'] for f in finals])} / "
                       f"{mean_sd([f['against'][o]['mean_reward'] for f in finals], 2, 1.0)}" for o in opponents]
                    + [mean_sd([f["min_reward"] for f in finals], 2, 1.0),
                       mean_sd([picks_spread(f) for f in finals]),
                       f"{np.mean([f['cpu_seconds'] for f in finals]) / 60:.1f}"])
    return markdown_table(["arm", "settings", "seeds", "ticks"] + [f"{o}: win % / reward" for o in opponents]
                          + ["min reward", "picks' spread over opponents, pts", "CPU min"], rows)


def hasp_reference_table(sub_run: Path, opponents: list[str]) -> str:
    """The bar the benchmark's arms are measured against: Table 4's rows of the sub-run (HASP with the
    paper's settings, Random-Ens, Self-Play) and its reference rows (hasp.py --references)."""
    hasp = pipeline.read_json(sub_run / "results.json", "results file").get("hasp", {})
    if "references" not in hasp:
        return f"({sub_run} has no reference rows: run python hasp.py --game generals --run-dir {sub_run} --references)"
    rows = []
    for name, r in {**hasp["table4"], **hasp["references"]}.items():
        rows.append([name, r[opponents[0]]["games_per_agent"]]
                    + [f"{100 * r[o]['win_rate']:.1f} / {signed(r[o]['reward'])}" for o in opponents]
                    + [signed(r["min"]["reward"])])
    best = hasp["best_sub_policy"]
    rows.append(["best sub-policy per opponent", "-"] + [f"{best[o]['agent']}: {signed(best[o]['reward'])}"
                                                         for o in opponents] + [signed(best["min"]["reward"])])
    return markdown_table(["reference", "games"] + [f"{o}: win % / reward" for o in opponents] + ["min reward"], rows)


def plot_hasp_bench(path: Path, arms: dict[str, list[dict]]) -> None:
    """Min reward over the opponents and win rate against FloBot at each scored tick count: each
    seed's points, one colour per arm."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    colours = plt.get_cmap("tab10" if len(arms) <= 10 else "tab20")   # one colour per arm, none repeated
    for k, (arm, runs) in enumerate(arms.items()):
        for r in runs:
            ticks = [p["ticks"] for p in r["points"]]
            for ax, ys in ((axes[0], [p["min_reward"] for p in r["points"]]),
                           (axes[1], [100 * p["against"]["FloBot"]["win_rate"] for p in r["points"]])):
                ax.plot(ticks, ys, marker="o", markersize=3, linewidth=0.8, alpha=0.6, color=colours(k % colours.N),
                        label=f"{arm} ({len(runs)} seeds)" if r is runs[0] and ax is axes[0] else None)
    axes[0].set_ylabel("min reward over the held-out agents and FloBot")
    axes[1].set_ylabel("wins against FloBot, %")
    for ax in axes:
        ax.set_xlabel("HASP training ticks")
        ax.xaxis.set_major_formatter(EngFormatter())
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("The HASP benchmark: the high-level policy over frozen sub-policies (each line one seed)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def run_hasp_bench(root: Path, arms: dict[str, list[dict]], before: dict) -> None:
    sub_runs = {r["key"]["sub_run"] for runs in arms.values() for r in runs}
    if len(sub_runs) != 1:
        raise ValueError(f"{root}: the arms were trained over different sub-runs ({', '.join(sorted(sub_runs))})")
    sub_run = Path(sub_runs.pop())
    opponents = list(next(iter(arms.values()))[0]["final"]["against"])
    text = "\n\n".join([
        f"### The HASP benchmark: the high-level policy over the frozen sub-policies of `{sub_run}`",
        "Each run: `hasp.py bench --run-dir DIR/<arm>_s<k> --seed k` with the settings named; scored against the "
        "run's held-out agents and FloBot on its Table 4 maps, seats alternated; win % / mean reward (the paper's) "
        "as mean +- sd over seeds; the min reward is Table 4's min column. The picks' spread: how far the shares of "
        "ticks HASP gives its sub-policies differ between opponents (0: it plays every opponent alike).",
        hasp_bench_table(arms),
        f"The bar: `{sub_run}`'s own Table 4 rows and reference rows, on the same maps:",
        hasp_reference_table(sub_run, opponents)]) + "\n"
    plot_hasp_bench(root / "curves.png", arms)
    nets.write_if_changed(root / "tables.md", text.encode())
    print(text)
    print(pipeline.report(root, ["tables.md", "curves.png"], before))


def plot_pools(root: Path) -> None:
    """root/curves.png, the pilots of a pool side by side: for each folder of ``root`` that is a
    generals run with CSP logs (csp.py --only csp), each generation's training score against the
    member it trains against (moving average over 25 iterations) and, with --csp-margin, its
    milestone scores on the milestone maps (dots)."""
    pilots = [d for d in sorted(root.iterdir()) if (d / "manifest.json").is_file()
              and any((d / "logs").glob("csp_*.csv*"))]
    if not pilots:
        raise FileNotFoundError(f"{root}: no pilot folder (a run with logs/csp_<i>.csv)")
    before = pipeline.snapshot(root)
    fig, axes = plt.subplots(1, len(pilots), figsize=(3.6 * len(pilots), 3.6), sharey=True, squeeze=False)
    for ax, pilot in zip(axes[0], pilots):
        stages = pipeline.read_json(pilot / "manifest.json", "run manifest")["stages"]
        names = sorted({p.name.split(".")[0] for p in (pilot / "logs").glob("csp_*.csv*")}, key=lambda n: int(n[4:]))
        for name in names:
            log = read_log(pilot / "logs" / f"{name}.csv")
            style = stages.get(name, {}).get("style")
            done = "" if name in stages else ", training"
            line, = ax.plot(log["samples"], 100 * smooth(log["win_rate"], 25),
                            label=f"{name}{f' ({style})' if style else ''}{done}")
            marks = stages.get(name, {}).get("milestones") or []
            ax.plot([m["samples"] for m in marks], [100 * m["score"] for m in marks], "o", color=line.get_color())
        ax.axhline(50, color="grey", linewidth=0.8, linestyle=":")
        ax.set_title(pilot.name, fontsize=9)
    axes[0][0].set_ylabel("score against its opponent, %")
    save_sample_axes(fig, axes[0], root / "curves.png", "Each pilot's generations in training against the member "
                                                         "they counter (lines); milestones of --csp-margin (dots)")
    print(pipeline.report(root, ["curves.png"], before))


def run_ablation(root: Path) -> None:
    before = pipeline.snapshot(root)
    hasp_arms = read_hasp_bench(root)
    if hasp_arms:
        run_hasp_bench(root, hasp_arms, before)
        return
    learner_arms = read_learner_runs(root)
    if learner_arms:
        against = scored_against(learner_arms)
        text = "\n\n".join([
            "### The learner benchmark: PPO from a checkpoint, trained against its `--opponent` (FloBot unless the "
            "flags name another; a diagnostic, not a paper result)",
            "Each run: `learner.py --run-dir DIR/<arm>_s<k> --ppo-seed k` from the clone of its `--start` (the "
            f"flags name any other than the default); wins against {against} "
            "in % over the same evaluation maps (never used in training) for every run, seats alternated; "
            "mean +- sd over seeds; CPU minutes of training alone.", learner_table(learner_arms)]) + "\n"
        plot_learner(root / "curves.png", learner_arms)
        levers = ["levers.png"] if plot_levers(root / "levers.png", learner_arms) else []
        nets.write_if_changed(root / "tables.md", text.encode())
        print(text)
        print(pipeline.report(root, ["tables.md", "curves.png", *levers], before))
        return
    arms = read_ablation(root)
    ppo_arms = {a: runs for a, runs in arms.items() if all("generation" in r for r in runs)}
    bc_arms = {a: runs for a, runs in arms.items() if a not in ppo_arms}
    parts, written = [], ["tables.md"]
    if ppo_arms:
        parts += ["### PPO levers: one generation trained from BC against a frozen opponent",
                  "Each run: `csp.py --until csp_1 --ppo-seed k` from one FloBot imitator; csp_0 is the "
                  "achievement-seeded sub-policy, csp_1 is trained only against the frozen csp_0. Scores = (wins + "
                  "draws/2) / games on the same evaluation maps (seed + 1) for every run, seats alternated; "
                  "mean +- sd over training seeds.", ablation_table(ppo_arms)]
        plot_ablation(root / "curves.png", ppo_arms)
        written.append("curves.png")
    if bc_arms:
        parts += ["### Warm-start levers: the FloBot imitator",
                  "Each run: `csp.py --until bc`. Accuracy = how often the clone's most likely action is FloBot's; "
                  "unseen = games on maps of seed + 1000 that no demonstration used; mean +- sd over seeds.",
                  warm_start_ablation_table(bc_arms)]
    text = "\n\n".join(parts) + "\n"
    nets.write_if_changed(root / "tables.md", text.encode())
    print(text)
    print(pipeline.report(root, written, before))


# the subcommands of one folder: what makes their files, and their usage
FOLDER_COMMANDS = {
    "ablation": (run_ablation, "usage: python plots.py ablation DIR\n\nThe tables (DIR/tables.md) and curves of an "
                               "ablation: DIR holds <arm>_s<seed>/ runs of csp.py --until csp_1, csp.py --until bc, "
                               "learner.py or hasp.py bench."),
    "pools": (plot_pools, "usage: python plots.py pools DIR\n\nDIR/curves.png: the training curves of the pool "
                          "pilots in DIR (runs of csp.py --only csp), each generation against the member it counters."),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] in (["ablation"], ["pools"]):
        make, usage = FOLDER_COMMANDS[argv[0]]
        if argv[1:2] in (["-h"], ["--help"]):
            print(usage)
            return 0
        if len(argv) != 2 or not Path(argv[1]).is_dir():
            print(usage if len(argv) != 2 else f"error: {argv[1]}: no such folder", file=sys.stderr)
            return 2
        try:
            make(Path(argv[1]))
        except (FileNotFoundError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        return 0
    return pipeline.stage_main(argv, {"rps": run_rps, "generals": run_generals}, "Tables and figures of the paper.",
                               help_groups=("run", "figures"), existing=True,
                               subcommands={"ablation DIR": "the tables and curves of an ablation folder (csp.py "
                                                            "--until, learner.py, hasp.py bench)",
                                            "pools DIR": "the training curves of the pool pilots in DIR"})


if __name__ == "__main__":
    sys.exit(main())
