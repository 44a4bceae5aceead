"""The pipeline every stage shares: each stage's config, the run directory and its records, and
the stage command line.

Owns: the configs of the two games (RPSConfig, GeneralsConfig: every flag of every stage,
recorded once in the run directory's ``manifest.json``) and the stage keys they give; ``Run``,
the build system that keeps stages up to date (their keys and the digests of the files they
read and wrote), resumes a stage part-way, stores results and evaluations, never mixes two
runs, and with ``--ray`` builds a stage as a Ray task; the stage command line of csp.py,
hasp.py and plots.py (``stage_main``), and the resumable benchmarks' (``benchmark_main``,
``benchmark_sweep``).

Imports the library (environments, nets, ppo, rewards, cluster): never evaluate.py or a stage.
What a stage evaluates goes through ``evaluate.cached``, which keeps it in the run.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import re
import signal
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import torch

try:
    import fcntl
except ImportError:  # no advisory locks (Windows): there, run one command per run directory at a time
    fcntl = None

import cluster
import generals_env
import nets
import options
import rewards
from options import option, reused


# =========================================================================== configs


@dataclass
class StageFlags:
    """The flags of every stage that say how a command runs, not what the run is."""
    quick: bool = option(False, "tiny budgets, in runs/quick/<game> unless --run-dir is given (a smoke test)", "run",
                         runtime=True)
    force: bool = option(False, "accept flags that differ from the run's manifest and retrain what they change", "run",
                         runtime=True)
    device: str = option("cpu", "cpu or cuda", "run", runtime=True, ppo="device", hasp_ppo="device")
    progress: bool = option(True, "show progress bars", "run", runtime=True)


@dataclass
class RPSConfig(StageFlags):
    """Every flag of the iterated-RPS stages (csp.py, hasp.py, plots.py --game rps)."""
    run_dir: str = option("runs/rps", "run directory: checkpoints, logs, manifest, results", "run", runtime=True)
    threads: int = option(1, "CPU threads of torch and the simulator (1 is fastest for these tiny nets)", "run",
                          minimum=1, runtime=True)
    seed: int = option(0, "sub-policy i trains with seed+i, self-play seed k with seed+k", "training", minimum=0,
                       keys=("policy",))
    n_subpolicies: int = option(10, "sub-policies, counting the scripted repeat as 0", "training", minimum=2)
    selfplay_seeds: int = option(3, "self-play baseline runs", "training", minimum=0)
    iterations: int = option(150, "PPO iterations per policy (the same for every policy)", "training",
                             minimum=1, keys=("policy",), ppo="iterations")
    n_envs: int = option(128, "games per rollout step", "training", minimum=1, keys=("policy",))
    n_steps: int = option(2, "rollout steps per env (one game = 2 steps)", "training", minimum=1, keys=("policy",),
                          ppo="n_steps")
    lr: float = option(5e-3, "Adam learning rate, annealed linearly", "training", above=0, keys=("policy",), ppo="lr")
    ent_coef: float = option(0.01, "entropy bonus", "training", keys=("policy",), ppo="ent_coef")
    network: str = option("symmetric", "symmetric: nets.SymmetricPolicy; mlp: plain nets.MLPPolicy", "training",
                          choices=["symmetric", "mlp"], keys=("policy",))
    hidden: int = option(64, "hidden width of the policy MLP", "training", minimum=1, keys=("policy",))
    tsne_points: int = option(12, "t-SNE points per sub-policy", "figures", minimum=1, runtime=True)
    tsne_games: int = option(30, "sampled moves per observation behind each t-SNE point", "figures",
                             minimum=1, runtime=True)

    QUICK = dict(n_subpolicies=3, selfplay_seeds=1, iterations=3, n_envs=16)


# The stages of a generals run whose key holds a field (options.option's ``keys``). Every PPO stage
# starts from the warm start, so its key holds the warm start's fields (the demonstrations' among
# them), and self-play's holds the PPO stages'; HASP's key is its own.
BC_KEY = ("bc", "ppo", "selfplay")
PPO_KEY, SELFPLAY_KEY = BC_KEY[1:], BC_KEY[2:]


def stage_key(cfg, stage: str, **extra) -> dict:
    """The config fields the key of ``stage`` holds (options.key_fields), each added after runs were
    made only where it differs from the value those runs had (``before``), plus ``extra``."""
    fields, before = options.key_fields(type(cfg), stage), options.later_values(type(cfg))
    if not fields:
        raise ValueError(f"no field of {type(cfg).__name__} is in the key of stage {stage!r}")
    key = {name: getattr(cfg, name) for name in fields if name not in before or getattr(cfg, name) != before[name]}
    return {**key, **extra}


RESUME_EVERY = 25  # PPO iterations between two saves of a training stage's resume state

# The seed streams of a generals run, as offsets from its --seed, named once so that no two uses
# meet the same maps by accident
EVAL_MAPS = 1          # every evaluation's maps (the tables', the pools'): never trained on
CURVE_MAPS = 2         # the FloBot budget curve's games
MILESTONE_MAPS = 3     # --csp-margin's milestone games: not the evaluation maps
HELDOUT_SEEDS = 100    # + the region's index in rewards.REGIONS: a held-out agent's training
SELFPLAY_SEEDS = 200   # + k: self-play seed k (each round r + 1000 r)
TABLE3_SEED = 300      # Table 3's agent trained against csp_1-3
DAGGER_SEEDS = 500     # + r: the games of DAgger round r
IMITATION_MAPS = 1000  # the clone's imitation score: FloBot-vs-FloBot games no demonstration used


@dataclass(frozen=True)
class Section:
    """A section of csp.py's generals pipeline after the warm start (csp.py builds it)."""
    label: str               # how its group of stages is named while it runs
    results: str | None      # the key it fills in results.json's "csp" section (None: its stages' records are all)
    after_chain: bool        # it reads the whole chain's sub-policies, so it runs after the others


# the sections in the order they run: --only names them, --until stops after one (or after bc, the
# warm start, or csp_1, the chain's first generation), plots.py names the one a run still lacks
GENERALS_SECTIONS = {"csp": Section("sub-policies", "chain", False),
                     "heldout": Section("held-out agents", "heldout_land", False),
                     "table3": Section("Table 3's agent", "table3", True),
                     "selfplay": Section("self-play baseline", None, False),
                     "tsne": Section("t-SNE inputs", None, True)}
UNTIL = ("bc", "csp_1", *GENERALS_SECTIONS, "all")


@dataclass
class GeneralsConfig(StageFlags):
    """Every flag of the generals stages (csp.py, hasp.py, plots.py --game generals)."""
    run_dir: str = option("runs/generals", "run directory: checkpoints, logs, manifest, results", "run", runtime=True)
    threads: int = option(2, "CPU threads of torch and of the simulator's batched kernels", "run",
                          minimum=1, runtime=True)
    seed: int = option(0, "seeds maps, demonstrations, networks and evaluation", "game", minimum=0,
                       keys=(*BC_KEY, "hasp"))
    max_ticks: int = option(400, "game length cap in ticks; a game still running is a draw", "game",
                            minimum=1, keys=(*BC_KEY, "hasp"))
    step_penalty: float = option(0.005, "the paper's reward on every tick that ends no game", "game",
                                 keys=(*BC_KEY, "hasp"))
    gamma: float = option(0.995, "discount (PPO, and the value targets of the BC warm start)", "game",
                          above=0, maximum=1, keys=(*BC_KEY, "hasp"), ppo="gamma")
    scale: float = option(1.0, "multiplies the sub-policies' training budgets (iterations, demonstration games)",
                          "training", above=0, keys=BC_KEY)
    channels: int = option(32, "ConvPolicy width", "training", minimum=1, keys=BC_KEY)
    trunk: str = option("plain", "ConvPolicy's shared layers: plain 3x3 convs (the paper's); board: residual "
                                 "blocks with dilated convs and a global pooling bias; unet: a small U-Net "
                                 "(12 -> 6 -> 3 and back, with skips); the last two see the whole board",
                        "training", choices=list(nets.TRUNKS), keys=BC_KEY)
    core: str = option("none", "none: the network decides from the planes alone; gru: it also carries a "
                               "memory through the game (a GRU over its pooled features, tick by tick)",
                       "training", choices=list(nets.CORES), keys=BC_KEY, before="none")
    n_shared: int = option(3, "conv layers shared by policy and value (the paper: 3)", "training",
                           minimum=1, keys=BC_KEY)
    n_head: int = option(2, "conv layers of each head", "training", minimum=0, keys=BC_KEY)
    demo_games: int = option(1800, "FloBot vs FloBot demonstration games (both seats recorded)", "training",
                             minimum=1, keys=BC_KEY)
    demo_random_games: int = option(600, "FloBot vs random-mover demonstration games (FloBot's seat recorded)",
                                    "training", minimum=0, keys=BC_KEY)
    bc_epochs: int = option(13, "behavioural cloning epochs (at most, with --bc-patience)", "training",
                            minimum=1, keys=BC_KEY)
    bc_lr: float = option(1e-3, "behavioural cloning learning rate", "training", above=0, keys=BC_KEY)
    bc_window: int = option(32, "with --core gru: ticks per stretch of game in a cloning minibatch (batch 256 = "
                                "256/window games side by side); the memory runs through whole games", "training",
                            minimum=1, keys=BC_KEY, before=32)
    bc_patience: int = option(2, "stop cloning once the loss on held-out games has not improved for this many "
                                 "epochs, keeping the best (0: run every --bc-epochs)", "training",
                              minimum=0, keys=BC_KEY)
    dagger_rounds: int = option(0, "DAgger rounds after cloning: the clone plays FloBot, a shadow FloBot labels "
                                   "its states, the clone is fitted on everything so far", "training",
                                minimum=0, keys=BC_KEY)
    dagger_games: int = option(100, "games the clone plays per DAgger round", "training", minimum=1, keys=BC_KEY)
    dagger_epochs: int = option(2, "cloning epochs per DAgger round", "training", minimum=1, keys=BC_KEY)
    bc_value_coef: float = option(0.5, "weight of fitting the value head to FloBot's returns in BC, under the reward "
                                       "PPO trains on (the paper's, with --shaping) (0: policy only, as in the runs "
                                       "committed before this default)", "training", keys=BC_KEY)
    observation: str = option("memory", "the networks' input: classic (the 18 planes of one tick) or memory (plus "
                                         "generals_env.MEMORY_PLANES: timing, own moves, what was seen)", "training",
                              choices=["classic", "memory"], keys=(*BC_KEY, "hasp"))
    precision: str = option("auto", "bf16 autocast for every network pass (faster on CPUs with AMX / AVX-512 bf16; "
                                    "falls back to fp32 elsewhere; docs/reference.md: its speed), or fp32; auto: "
                                    "bf16 where native. How a command runs, like --device: each stage records what "
                                    "it used", "run",
                            choices=["auto", *nets.PRECISIONS], runtime=True, ppo="precision", hasp_ppo="precision")
    compile: str = option("auto", "torch.compile the networks' passes in PPO training: on, off, or auto (on where "
                                  "a compiler is at hand, off with --quick); more samples per second at a start-up "
                                  "cost of compiling each policy (docs/reference.md: how much). How a command runs, "
                                  "like --precision: not part of a stage's key", "run",
                          choices=list(nets.COMPILE_CHOICES), runtime=True)
    n_envs: int = option(32, "games per PPO rollout step", "training", minimum=1, keys=(*PPO_KEY, "hasp"))
    n_steps: int = option(64, "PPO rollout steps per game", "training", minimum=1, keys=(*PPO_KEY, "hasp"),
                          ppo="n_steps", hasp_ppo="n_steps")
    iterations: int = option(1464, "PPO iterations per policy (every policy gets the same; 1464 x 32 games x 64 "
                                   "steps: 3M samples, the default run's budget per generation)",
                             "training", minimum=1, keys=PPO_KEY, ppo="iterations")
    update_epochs: int = option(1, "PPO passes over each rollout (docs/learner.md: what passes and minibatches "
                                   "learn per sample and per CPU second)",
                                "training", minimum=1, keys=PPO_KEY, ppo="update_epochs")
    n_minibatches: int = option(8, "PPO minibatches per pass over a rollout", "training",
                                minimum=1, keys=PPO_KEY, before=4, ppo="n_minibatches")
    lr: float = option(3e-4, "PPO Adam learning rate", "training", above=0, keys=(*PPO_KEY, "hasp"), ppo="lr")
    anneal_lr: bool = option(True, "anneal PPO's learning rate linearly to 0 over each policy's iterations "
                                   "(--no-anneal-lr: constant)", "training", keys=PPO_KEY, ppo="anneal_lr")
    ent_coef: float = option(0.003, "PPO entropy bonus", "training", keys=PPO_KEY, ppo="ent_coef")
    gae_lambda: float = option(0.95, "PPO's GAE lambda", "training", minimum=0, maximum=1, keys=PPO_KEY,
                               ppo="gae_lambda")
    critic_warmup: int = option(0, "first PPO iterations of each policy that fit only the critic's own layers "
                                   "(the cloned policy untouched)", "training", minimum=0, keys=PPO_KEY,
                                ppo="critic_warmup")
    clip_coef: float = option(0.2, "PPO's surrogate (and value) clipping", "training",
                              above=0, keys=PPO_KEY, before=0.2, ppo="clip_coef")
    clip_vloss: bool = option(True, "clip PPO's value loss like the policy (--no-clip-vloss: unclipped)", "training",
                              keys=PPO_KEY, before=True, ppo="clip_vloss")
    vf_coef: float = option(0.5, "PPO's value loss weight", "training", minimum=0, keys=PPO_KEY, before=0.5,
                            ppo="vf_coef")
    max_grad_norm: float = option(0.5, "PPO's gradient norm clip", "training", above=0, keys=PPO_KEY, before=0.5,
                                  ppo="max_grad_norm")
    target_kl: float = option(0.0, "stop a PPO update's epochs early above this approximate KL (0: never)",
                              "training", minimum=0, keys=PPO_KEY, before=0.0, ppo="target_kl")
    lr_warmup: int = option(0, "PPO iterations of linear learning-rate warm-up (0: none)", "training",
                            minimum=0, keys=PPO_KEY, before=0, ppo="lr_warmup")
    adv_keep: float = option(1.0, "share of each PPO minibatch, by largest |advantage|, in the policy loss",
                             "training", above=0, maximum=1, keys=PPO_KEY, before=1.0, ppo="adv_keep")
    value_lr_scale: float = option(1.0, "learning rate of the critic's own layers as a multiple of --lr", "training",
                                   above=0, keys=PPO_KEY, before=1.0, ppo="value_lr_scale")
    kl_coef: float = option(0.0, "weight of KL(policy || the FloBot imitator) in every PPO loss: fine-tuning "
                                 "that keeps the clone's skills (0: off)", "training", minimum=0, keys=PPO_KEY,
                            ppo="kl_coef")
    shaping: float = option(1.0, "weight of potential-based shaping gamma*Phi(s')-Phi(s) on army, land and "
                                 "city balance (GeneralsReward; the optimal policy is unchanged; 0: off)",
                            "training", minimum=0, keys=PPO_KEY)
    ppo_seed: int = option(0, "added to every PPO stage's seed (the demonstrations and the clone keep --seed, "
                              "the evaluation maps too): repeats of the same training on other seeds", "training",
                           minimum=0, keys=PPO_KEY)
    n_subpolicies: int = option(6, "CSP generations after the seed sub-policy (the paper: 6)", "training",
                                minimum=3, why="Table 3 uses sub-policies 1-3", keys=SELFPLAY_KEY)
    achievement_coef: float = option(0.1, "achievement bonus per tile gained in the rewarded area", "training",
                                     keys=PPO_KEY)
    csp_opponent: str = option("previous", "whom CSP generation i trains against: previous (csp_{i-1}, the paper's "
                                           "chain) or first (csp_0 alone; with a Self-Play checkpoint as csp_0, its "
                                           "exploiters, as AlphaStar's main exploiters)", "training",
                               choices=["previous", "first"], keys=PPO_KEY, before="previous")
    csp_styles: str = option("", "achievement styles of the CSP generations, comma-separated, one per generation "
                                 f"in turn ({', '.join(rewards.STYLES)}): each starts with its bonus at "
                                 "--achievement-coef, annealed to 0 over its first third ('': the paper's reward "
                                 "alone)", "training", keys=PPO_KEY, before="")
    csp_margin: float = option(0.0, "stop a CSP generation once it scores at least this against its opponent at a "
                                    "milestone (--iterations is then a cap; 0: every --iterations)", "training",
                               minimum=0, maximum=1, keys=PPO_KEY, before=0.0)
    milestone_iterations: int = option(488, "PPO iterations between two milestones of --csp-margin (488 x 32 games x "
                                            "64 steps: 1M samples)", "training", minimum=1, keys=PPO_KEY, before=488)
    milestone_games: int = option(200, "games of a --csp-margin milestone (seats alternated, maps of seed + 3)",
                                  "training", minimum=2, keys=PPO_KEY, before=200)
    bc_from: str = option("", "take bc.pt (and its record) from this run directory instead of imitating FloBot "
                              "again, when its warm-start flags are this run's: ablations of the later stages share "
                              "one clone ('': imitated here)", "training", before="")
    seed_policy: str = option("", "take csp_0 from this checkpoint instead of training it, so that every arm of an "
                                  "ablation of the later generations meets the same csp_0 (runs/generals states "
                                  "its own in its manifest: the 1M run's csp_0; '': trained)", "training")
    heldout_from: str = option("", "take the held-out agents from this run directory instead of training them (the "
                                   "same files), so that runs of other budgets meet the same test agents "
                                   "(runs/generals states its own in its manifest; '': trained)", "training",
                               before="")
    selfplay_seeds: int = option(1, "self-play baseline runs", "training", minimum=1, why="Table 4 compares against it")
    selfplay_bc_weight: float = option(0.2, "share of self-play games against the FloBot imitator", "training",
                                       minimum=0, maximum=1, keys=SELFPLAY_KEY)
    curve_rounds: int = option(0, "extra self-play rounds for seed 0 that only extend the FloBot budget curve "
                                  "(evaluate.py curve); the baseline keeps its budget", "training", minimum=0)
    hasp_seeds: int = option(3, "HASP training runs", "hasp", minimum=1)
    hasp_iterations: int = option(64, "PPO iterations per HASP run (64 x 32 games x 64 picks of 16 ticks: 2M ticks)",
                                  "hasp", minimum=1, keys=("hasp",))
    hasp_update_epochs: int = option(4, "PPO passes over each HASP rollout", "hasp", minimum=1, keys=("hasp",),
                                     hasp_ppo="update_epochs")
    hasp_ent_coef: float = option(0.01, "entropy bonus on the choice of sub-policy", "hasp", keys=("hasp",),
                                  hasp_ppo="ent_coef")
    hasp_lr: float = option(1e-2, "Adam learning rate of the high-level policy, annealed linearly to 0 (the "
                                  "default is the HASP benchmark's choice: docs/hasp.md)", "hasp", above=0,
                            keys=("hasp",), before=3e-4, hasp_ppo="lr")
    hasp_ent_anneal: bool = option(False, "anneal HASP's entropy bonus linearly to 0 over its iterations", "hasp",
                                   keys=("hasp",), before=False, hasp_ppo="anneal_ent")
    meta_channels: int = option(16, "width of the high-level network", "hasp", minimum=1, keys=("hasp",))
    meta_layers: int = option(2, "conv layers of the high-level network before its global pooling", "hasp",
                              minimum=1, keys=("hasp",), before=2)
    meta_trunk: str = option("none", "the high-level network's first layers: none (its own convs alone) or clone "
                                     "(below them the FloBot clone's shared layers, copied from the run's bc.pt and "
                                     "trained on)", "hasp", choices=["none", "clone"], keys=("hasp",), before="none")
    meta_summary: bool = option(False, "HASP's heads also read where each side's land lies and the public scores "
                                       "(nets.opponent_summary)", "hasp", keys=("hasp",), before=False)
    meta_core: str = option("none", "the high-level network's memory of the game: none, or gru (its heads also read "
                                    "a GRU cell over its pooled features at each pick, reset at a game's start)", "hasp",
                            choices=list(nets.CORES), keys=("hasp",), before="none")
    hasp_interval: int = option(16, "ticks each pick of a sub-policy lasts (the paper: 1, a pick every tick); the "
                                   "high-level policy trains on one decision per pick, with gamma ** interval",
                                "hasp", minimum=1, keys=("hasp",), before=1)
    hasp_opponent: str = option("pool", "whom HASP trains against: self (both seats play HASP, Algorithm 1), "
                                        "pool (seat 1 plays, each game, one of the frozen sub-policies or HASP's "
                                        "latest self) or hardest (the same pool, each game's member drawn by how "
                                        "little HASP scores against it)", "hasp", choices=["self", "pool", "hardest"],
                                keys=("hasp",), before="self")
    paper_hasp_seeds: int = option(3, "HASP runs with the paper's settings (a pick every tick, self-play, and every "
                                      "other lever at the value runs had before it), Table 4's paper row beside ours "
                                      "(0: none)", "hasp", minimum=0, before=0)
    paper_hasp_iterations: int = option(120, "PPO iterations per run of the paper's HASP (120 x 32 games x 64 "
                                              "ticks, both seats learning: 0.5M samples, as in the 1M run)", "hasp",
                                         minimum=1)
    eval_only: bool = option(False, "hasp.py: train nothing, only evaluate the run's HASP checkpoints", "hasp",
                             runtime=True)
    until: str = option("all", "csp.py: stop after this stage (bc: the warm start and its evaluation only; "
                               "csp_1: csp_0 and one generation against it, a PPO ablation)", "run",
                        choices=list(UNTIL), runtime=True)
    only: str = option("", "csp.py: build the warm start (or reuse it), then only these sections, comma-separated "
                           f"({', '.join(GENERALS_SECTIONS)}; table3 and tsne need the whole chain): two commands "
                           "on one run directory may build different sections side by side", "run", runtime=True)
    ray: str = option("", "run the training stages and the evaluations' games as Ray tasks, independent stages side "
                          "by side (cluster.py): alone, on a Ray of this machine's cores (or the cluster in "
                          "RAY_ADDRESS); with an address, on the cluster there. The same results (default: in "
                          "this process)", "run", runtime=True,
                      alone=cluster.default_address)
    eval_games: int = option(200, "games per evaluated pair of csp.py (seats alternated)", "evaluation",
                             minimum=2, runtime=True)
    references: bool = option(False, "hasp.py: Table 4's reference rows too: each sub-policy alone, the best of them "
                                     "per opponent, Random-Ens with one pick per game, and the LP route (the Nash "
                                     "mixture of the sub-policies' payoff matrix, one sub-policy drawn per game); "
                                     "kept by the run once asked for", "evaluation", runtime=True)
    nash_games: int = option(200, "games per pair of sub-policies in the payoff matrix of the LP route",
                             "evaluation", minimum=2, runtime=True)
    hasp_eval_games: int = option(500, "games per agent and opponent of Table 4 (hasp.py)", "evaluation",
                                  minimum=2, runtime=True)
    probe_states: int = option(64, "probe states behind the t-SNE of the sub-policies", "figures",
                               minimum=2, runtime=True)
    tsne_points: int = option(8, "t-SNE points per sub-policy (probe states split into groups)", "figures",
                              minimum=2, runtime=True)
    gif_ticks: int = option(300, "longest game of the HASP-vs-FloBot GIF, in ticks", "figures", minimum=1, runtime=True)

    QUICK = dict(max_ticks=150, channels=8, n_head=1, demo_games=4, demo_random_games=2, bc_epochs=1, n_envs=8,
                 n_steps=16, iterations=2, n_subpolicies=3, selfplay_seeds=1, eval_games=8, threads=1,
                 hasp_interval=4, paper_hasp_seeds=1, paper_hasp_iterations=2,
                 hasp_seeds=1, hasp_iterations=2, hasp_eval_games=8, nash_games=8, probe_states=16, tsne_points=4, gif_ticks=40)

    @property
    def eval_maps(self) -> int:
        """The seed of every evaluation's maps (EVAL_MAPS from --seed)."""
        return self.seed + EVAL_MAPS

    @property
    def imitation_maps(self) -> int:
        """The seed of the imitation score's games (IMITATION_MAPS from --seed)."""
        return self.seed + IMITATION_MAPS

    def budget(self, name: str) -> int:
        """A training budget after --scale: iterations, demo_games or demo_random_games."""
        value = getattr(self, name)
        return max(1 if name != "demo_random_games" else 0, round(value * self.scale))


CONFIGS = {"rps": RPSConfig, "generals": GeneralsConfig}

def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def from_record(cfg):
    """``cfg`` with each field tagged ``from_record=FILE`` (an input a benchmark arm is made from,
    such as the checkpoint it starts from) that is given as '' filled in from the key its run
    directory's FILE recorded: a rerun of an arm needs no more than its folder. A new run must give
    it: a ValueError names the flag."""
    for f in dataclasses.fields(cfg):
        record_file = f.metadata.get("from_record")
        if record_file is None or getattr(cfg, f.name):
            continue
        record = Path(cfg.run_dir) / record_file
        recorded = read_json(record, "benchmark record").get("key", {}).get(f.name) if record.is_file() else None
        if not recorded:
            raise ValueError(f"{flag(f.name)} is needed: {cfg.run_dir} has no {record_file} that names one "
                             f"(a new run); give it, e.g. {flag(f.name)} PATH")
        cfg = dataclasses.replace(cfg, **{f.name: recorded})
    return cfg


def validate(cfg) -> None:
    """Raise ValueError naming the first flag whose value is out of the range its field declares
    (``minimum``, ``above``, ``maximum`` in the field's metadata)."""
    for f in dataclasses.fields(cfg):
        value, limits = getattr(cfg, f.name), f.metadata
        if "choices" in limits and value not in limits["choices"]:
            raise ValueError(f"{flag(f.name)} must be one of {', '.join(limits['choices'])}, got {value!r}")
        for bound, fails, text in (("minimum", lambda v, b: v < b, ">="), ("above", lambda v, b: v <= b, ">"),
                                   ("maximum", lambda v, b: v > b, "<=")):
            if bound in limits and fails(value, limits[bound]):
                why = f" ({limits['why']})" if "why" in limits else ""
                raise ValueError(f"{flag(f.name)} must be {text} {limits[bound]}{why}, got {value}")
    if isinstance(cfg, GeneralsConfig) and cfg.probe_states < cfg.tsne_points:
        raise ValueError(f"--probe-states ({cfg.probe_states}) must be at least --tsne-points ({cfg.tsne_points})")
    if isinstance(cfg, GeneralsConfig) and cfg.csp_styles:
        unknown = [style for style in cfg.csp_styles.split(",") if style not in rewards.STYLES]
        if unknown:
            raise ValueError(f"--csp-styles takes a comma-separated list of {', '.join(rewards.STYLES)}; "
                             f"got {', '.join(unknown)}")
    if isinstance(cfg, GeneralsConfig) and cfg.only:
        if any(s not in GENERALS_SECTIONS for s in cfg.only.split(",")):
            raise ValueError(f"--only takes a comma-separated list of {', '.join(GENERALS_SECTIONS)}; got {cfg.only!r}")
        if cfg.until != "all":
            raise ValueError("give --only or --until, not both")
    nets.check_device(cfg.device)


PAPER_HASP = "HASP (paper's settings)"  # Table 4's method of the hasp_paper_<k> seeds

# The paper's HASP (Algorithm 1, section 3.3): a pick every tick, trained in self-play, a small
# network over the board alone, Adam at PPO's usual 3e-4, a constant entropy bonus
PAPER_HASP_SETTINGS = dict(hasp_interval=1, hasp_opponent="self", hasp_lr=3e-4, hasp_ent_anneal=False,
                           meta_layers=2, meta_trunk="none", meta_summary=False, meta_core="none")


def paper_config(cfg: GeneralsConfig) -> GeneralsConfig:
    """The paper's HASP on this run: PAPER_HASP_SETTINGS, for --paper-hasp-iterations iterations."""
    return dataclasses.replace(cfg, **PAPER_HASP_SETTINGS, hasp_iterations=cfg.paper_hasp_iterations)


def bc_key(cfg: GeneralsConfig) -> dict:
    """The warm start's stage key; the value targets depend on --shaping only when the value head is fitted."""
    return stage_key(cfg, "bc", **({"value_shaping": cfg.shaping} if cfg.bc_value_coef else {}))


# The trained stages of a generals run, by name, and the key each one's result depends on: csp.py
# and hasp.py key their stages by this table, and the tests check every committed manifest against it.
GENERALS_STAGES = (
    (r"bc", lambda cfg, name: bc_key(cfg)),
    (r"csp_\d+|heldout_\w+|vs_csp123", lambda cfg, name: stage_key(cfg, "ppo")),
    (r"selfplay_\d+_round(\d+)", lambda cfg, name: stage_key(cfg, "selfplay", round=int(name.group(1)))),
    (r"selfplay_\d+", lambda cfg, name: stage_key(cfg, "selfplay")),
    (r"hasp_\d+", lambda cfg, name: stage_key(cfg, "hasp")),
    (r"hasp_paper_\d+", lambda cfg, name: stage_key(paper_config(cfg), "hasp")),
)


def generals_stage_key(cfg: GeneralsConfig, stage: str) -> dict | None:
    """The key of the generals stage named ``stage`` (GENERALS_STAGES; None: not a trained stage)."""
    for pattern, key in GENERALS_STAGES:
        if name := re.fullmatch(pattern, stage):
            return key(cfg, name)
    return None


@dataclass
class HASPBenchConfig:
    """Every flag of ``python hasp.py bench``."""
    run_dir: str = option("runs/hasp_bench/paper_s0", "this arm and seed's folder: bench.json, resume.pt (while "
                                                      "unfinished), hasp.pt, logs/train.csv", "run", runtime=True)
    sub_run: str = option("", "the finished run whose sub-policies HASP picks from and whose held-out agents and "
                              "FloBot score it, e.g. runs/generals_1m_value (default: '', the one the arm's "
                              "bench.json names; a new arm must give it)", "run", from_record="bench.json")
    device: str = reused(GeneralsConfig, "device", ppo=None)
    threads: int = reused(GeneralsConfig, "threads", 1)
    precision: str = reused(GeneralsConfig, "precision", ppo=None)
    compile: str = option("off", "torch.compile the high-level network in training (on, off, auto)", "run",
                          choices=list(nets.COMPILE_CHOICES), runtime=True)
    progress: bool = reused(GeneralsConfig, "progress")
    seed: int = option(0, "seeds torch, the network and the training maps (stream 2000 + seed, never the "
                          "evaluation's)", "run", minimum=0)
    samples: int = option(500_000, "training budget in ticks played by HASP's learning seats (with a pick "
                                   "every k ticks, k ticks per decision), the same for every interval", "budget",
                          minimum=1)
    eval_samples: str = option("0,500000,2000000,5000000", "tick counts at which HASP is saved and scored", "budget",
                               runtime=True)
    eval_games: int = option(200, "games per opponent per score (seats alternated)", "budget", minimum=2, runtime=True)
    eval_seed: int = option(1, "seed of the evaluation maps (the sub-run's Table 4 maps: its --seed + 1)", "budget",
                            minimum=0)
    max_ticks: int = reused(GeneralsConfig, "max_ticks")
    step_penalty: float = reused(GeneralsConfig, "step_penalty")
    gamma: float = option(0.995, "discount per tick (the high-level policy's per pick: gamma ** --hasp-interval)",
                          "game", above=0, maximum=1)
    observation: str = reused(GeneralsConfig, "observation", group="game")
    # by default the paper's HASP, where the benchmark's first arms started
    hasp_opponent: str = reused(GeneralsConfig, "hasp_opponent", PAPER_HASP_SETTINGS["hasp_opponent"])
    hasp_interval: int = reused(GeneralsConfig, "hasp_interval", PAPER_HASP_SETTINGS["hasp_interval"])
    hasp_ent_coef: float = reused(GeneralsConfig, "hasp_ent_coef")
    hasp_ent_anneal: bool = reused(GeneralsConfig, "hasp_ent_anneal", before=False)
    hasp_update_epochs: int = reused(GeneralsConfig, "hasp_update_epochs")
    meta_channels: int = reused(GeneralsConfig, "meta_channels")
    meta_layers: int = reused(GeneralsConfig, "meta_layers")
    meta_trunk: str = reused(GeneralsConfig, "meta_trunk", before="none")
    meta_summary: bool = reused(GeneralsConfig, "meta_summary", before=False)
    meta_core: str = reused(GeneralsConfig, "meta_core", before="none")
    n_envs: int = reused(GeneralsConfig, "n_envs", group="hasp")
    n_steps: int = reused(GeneralsConfig, "n_steps", group="hasp", ppo=None)
    lr: float = option(PAPER_HASP_SETTINGS["hasp_lr"], "Adam learning rate", "hasp", above=0, hasp_ppo="lr")


# =========================================================================== the run directory


def read_json(path: Path, what: str) -> dict:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e}); it is not a {what}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not a {what}")
    return data


# Results are rewritten only when some number moved by more than this (absolute, or relative to its
# size): floating point differs between CPUs (AVX2 against AVX-512 kernels, about 1e-7 here), and a
# committed file must not change on a rerun that computed the same thing.
RESULTS_TOLERANCE = 1e-6


def same_within(old, new, tolerance: float) -> bool:
    """Whether two JSON values are equal, numbers within ``tolerance`` (absolute or relative)."""
    if isinstance(old, dict) and isinstance(new, dict):
        return old.keys() == new.keys() and all(same_within(old[k], new[k], tolerance) for k in old)
    if isinstance(old, list) and isinstance(new, list):
        return len(old) == len(new) and all(same_within(a, b, tolerance) for a, b in zip(old, new))
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (old, new)):
        return type(old) is type(new) and old == new  # strings, booleans, null (true is not 1 in JSON)
    return old == new or (math.isfinite(old) and math.isfinite(new)
                          and math.isclose(old, new, rel_tol=tolerance, abs_tol=tolerance))


def write_json(path: Path, data: dict, tolerance: float = 0.0) -> bool:
    """Write ``data`` atomically unless the file already holds the same (numbers within ``tolerance``):
    then the file is left byte for byte as it was. True if written."""
    new = json.loads(json.dumps(data))
    if path.is_file():
        try:
            if same_within(json.loads(path.read_text()), new, tolerance):
                return False
        except json.JSONDecodeError:
            pass  # an unreadable file is replaced
    nets.atomic_write(path, lambda f: f.write((json.dumps(data, indent=1) + "\n").encode()))
    return True


def snapshot(folder: Path) -> dict[str, str]:
    """{file name: SHA-256} of the files directly in ``folder`` (none if it does not exist). The temp
    files of another command's atomic writes (``.<name>.*.tmp``) come and go: they are left out."""
    digests = {}
    for p in Path(folder).glob("*") if Path(folder).is_dir() else ():
        try:
            if p.is_file() and not p.name.startswith("."):
                digests[p.name] = nets.file_digest(p)
        except FileNotFoundError:   # replaced or removed by another command while this one looked
            pass
    return digests


def report(folder: Path, names: Sequence[str], before: dict[str, str]) -> str:
    """'wrote A, B; C unchanged in FOLDER': which of ``names`` differ from the ``snapshot`` taken before."""
    now = snapshot(folder)
    changed = [n for n in names if now.get(n) != before.get(n)]
    same = [n for n in names if n not in changed]
    parts = ([f"wrote {', '.join(changed)}"] if changed else []) + ([f"{', '.join(same)} unchanged"] if same else [])
    return f"{'; '.join(parts)} in {folder}"


def writable_folder(path: str | Path, flag: str, make: bool = True) -> Path:
    """``path`` as a folder this command can write in (made, with ``make``, if it is missing), checked
    before any work starts; else a ValueError that names ``flag`` and what is wrong."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {path}: that is a file, not a folder")
    existing = next((p for p in [path, *path.parents] if p.exists()), Path("."))
    if not existing.is_dir():
        raise ValueError(f"{flag} {path}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: {existing} is not writable")
    if make:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise ValueError(f"{flag} {path}: cannot make that folder ({error.strerror or error})") from None
    return path


class Run:
    """A run directory and its ``manifest.json``: the run's config (every non-runtime flag), each
    stage's record (the config fields it depends on, the SHA-256 of the files it read and wrote,
    its training time and samples) and the files that make up the run (``members``: sub-policies,
    self-play seeds, ...), which later stages use instead of looking for files.

    A stage is up to date when its record's key equals the current one and every file it read
    or wrote still has the recorded digest: a retrained predecessor invalidates everything after
    it, whichever command retrained it. Evaluations live in ``evaluations.json`` with the
    digests of the agents, the seed and the game settings; a stored evaluation with at least as
    many games is reused, and a smaller one never replaces it.

    Two commands may work on one run side by side when they build different stages (``csp.py
    --only``): each reads the shared files again before it checks a stage and rewrites them under
    a lock on the directory, keeping the other's records (``locked``, ``refresh``).

    With ``--ray`` a stage built with ``remote=True`` runs as a Ray task (``remote_build``: its input
    files go by content, its files come back and this process writes them), and ``side_by_side``
    runs independent parts of the pipeline in threads of this process, so that their tasks run
    at once; the thread lock in ``locked`` keeps the threads' records apart.
    """

    def __init__(self, cfg, game: str):
        self.dir, self.game, self.cfg = Path(cfg.run_dir), game, cfg
        self.manifest_path, self.evaluations_path = self.dir / "manifest.json", self.dir / "evaluations.json"
        if nets.remove_stale_temp_files(self.dir):
            print(f"{self.dir}: removed the temp files of an interrupted write")
        self.manifest = {"game": game, "config": {}, "stages": {}, "members": {}}
        if self.manifest_path.exists():
            self.manifest = read_json(self.manifest_path, "run manifest")
            if self.manifest.get("game") != game:
                raise ValueError(f"{self.dir} holds a {self.manifest.get('game')!r} run, not {game!r}; "
                                 f"choose another --run-dir")
        recorded = self.manifest["config"]
        # a field added later, at the value the run had before it, stays out of a manifest that lacks it:
        # rerunning an old run leaves its manifest as it was
        runtime, before = options.runtime_fields(type(cfg)), options.later_values(type(cfg))
        self.manifest["config"] = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in runtime
                                   and not (recorded and k not in recorded and before.get(k, ...) == v)}
        self.evaluations = self.stored_evaluations()
        self.own_stages, self.own_members = set(), set()  # what this command wrote: kept when the disk is merged in
        self.before = snapshot(self.dir)  # what the files were when the command began, for report()
        self.thread_lock = threading.Lock()  # side_by_side's threads share the records
        self.local = threading.local()  # per thread: the open stage group, its reused stages, the stage being built

    def __getstate__(self) -> dict:
        """What a Ray task gets of the run (remote_build): no locks, this thread's stage being built."""
        state = {k: v for k, v in self.__dict__.items() if k not in ("thread_lock", "local")}
        return dict(state, building=getattr(self.local, "building", None))

    def __setstate__(self, state: dict) -> None:
        building = state.pop("building")
        self.__dict__.update(state, thread_lock=threading.Lock(), local=threading.local())
        self.building = building

    @property
    def building(self) -> dict:
        """The stage this thread is building: dict(stage, key, inputs), what its resume state is stamped with."""
        return self.local.building

    @building.setter
    def building(self, value: dict) -> None:
        self.local.building = value

    @classmethod
    def open(cls, config_cls, game: str, given: dict, existing: bool = False) -> "Run":
        """The run for the flags ``given`` on the command line: flags not given come from the run's
        manifest (then --quick, then the defaults); a given flag that differs from the manifest
        stops here, naming it, unless --force. ``existing``: the command reads a run (hasp.py,
        plots.py), so one without a manifest is refused rather than made."""
        preset = dict(config_cls.QUICK) if given.get("quick") else {}
        if given.get("quick") and "run_dir" not in given:
            preset["run_dir"] = f"runs/quick/{game}"
        asked = {**preset, **given}  # --quick's budgets count as asked for
        run_dir = Path(asked.get("run_dir", config_cls.run_dir))
        if existing and not (run_dir / "manifest.json").is_file():
            what = "no such run directory" if not run_dir.exists() else "not a run directory (no manifest.json)"
            raise FileNotFoundError(f"--run-dir {run_dir}: {what}; make the run first with python csp.py --game "
                                    f"{game} --run-dir {run_dir}")
        writable_folder(run_dir, "--run-dir", make=False)
        recorded = {}
        if (run_dir / "manifest.json").exists():
            recorded = read_json(run_dir / "manifest.json", "run manifest").get("config", {})
        differing = [k for k, v in asked.items() if k in recorded and recorded[k] != v]
        if differing and not given.get("force"):
            changes = ", ".join(f"{flag(k)} {asked[k]} (the run has {recorded[k]})" for k in differing)
            raise ValueError(f"{run_dir} was made with other flags: {changes}. Use a new --run-dir for a new run, "
                             f"or --force to retrain the stages these flags change")
        names = {f.name for f in dataclasses.fields(config_cls)}
        values = dict(options.later_values(config_cls)) if recorded else {}   # a run made before them
        values.update({k: v for k, v in recorded.items() if k in names and k not in options.runtime_fields(config_cls)})
        values.update(asked)
        cfg = config_cls(**values)
        validate(cfg)
        if hasattr(cfg, "precision"):  # what will run: auto, or bf16 where the device has no bf16 units
            cfg.precision = nets.resolve_precision(cfg.precision, cfg.device)
        if hasattr(cfg, "compile"):  # what will run: on or off (--quick's stages are too short to repay it)
            auto_off = cfg.compile == "auto" and cfg.quick
            cfg.compile = "on" if not auto_off and nets.resolve_compile(cfg.compile, cfg.device) else "off"
        torch.set_num_threads(cfg.threads)
        generals_env.set_threads(cfg.threads)  # the simulator's kernels too: --threads bounds the whole command
        return cls(cfg, game)

    # ---- stages

    def path(self, name: str) -> Path:
        return self.dir / name

    def digests(self, names: Sequence[str]) -> dict | None:
        """{name: SHA-256} of files in the run directory; None if one is missing."""
        if not all(self.path(n).is_file() for n in names):
            return None
        return {n: nets.file_digest(self.path(n)) for n in names}

    def recorded_digest(self, path: str | Path) -> str | None:
        """The SHA-256 the manifest recorded for a file of this run when a stage made it, else None."""
        path = Path(path)
        if not path.is_relative_to(self.dir):
            return None
        name = str(path.relative_to(self.dir))
        return next((record["files"][name] for record in self.manifest["stages"].values()
                     if name in record.get("files", {})), None)

    @contextlib.contextmanager
    def locked(self):
        """Hold an exclusive lock on the run directory (flock on the folder itself) while the shared
        files are read and rewritten, so that two commands on one run never lose each other's records
        (and the thread lock, for side_by_side's threads in this one). Not reentrant."""
        self.dir.mkdir(parents=True, exist_ok=True)
        with self.thread_lock:
            if fcntl is None:
                yield
                return
            fd = os.open(self.dir, os.O_RDONLY)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                yield
            finally:
                os.close(fd)  # closing releases the lock

    def refresh(self) -> None:
        """Merge the manifest on disk into this one (call under ``locked``): the stages and members this
        command wrote keep its records, every other one takes the disk's, which another command
        working on the same run may have added since this one began."""
        if not self.manifest_path.exists():
            return
        disk = read_json(self.manifest_path, "run manifest")
        for part, own in (("stages", self.own_stages), ("members", self.own_members)):
            self.manifest[part] = {**disk.get(part, {}), **{n: self.manifest[part][n] for n in own}}

    def stage(self, name: str, key: dict, inputs: Sequence[str], build: Callable[[], dict],
              at_least: str | None = None, remote: bool = False) -> dict:
        """Run ``build`` unless stage ``name`` is up to date; return its record.

        build() writes the stage's files and returns dict(files=[names], **facts) (seconds,
        samples, metrics: plain data kept in the record). ``at_least``: a key field (a number of
        games) for which a record with a larger value is up to date too, so that a smaller
        measurement never replaces a larger one. ``remote``: build reads no file of this machine
        but the run's ``inputs`` (and its resume state), so that with --ray it runs as a Ray task."""
        with self.locked():
            self.refresh()
        record = self.manifest["stages"].get(name)

        def same_key(stored: dict) -> bool:
            if at_least is None:
                return stored == key
            return ({k: v for k, v in stored.items() if k != at_least} == {k: v for k, v in key.items() if k != at_least}
                    and stored.get(at_least, -1) >= key[at_least])
        current = record is not None and same_key(record["key"]) and set(record["inputs"]) == set(inputs) \
            and self.digests(list(record["inputs"])) == record["inputs"]
        changed = [n for n in (record or {}).get("files", {}) if current and self.path(n).is_file()
                   and nets.file_digest(self.path(n)) != record["files"][n]]
        if changed and not getattr(self.cfg, "force", False):   # corrupt, or overwritten by hand: never silently
            raise ValueError(f"{', '.join(changed)} in {self.dir} differ{'s' if len(changed) == 1 else ''} from what "
                             f"stage {name} made (the SHA-256 in manifest.json): restore "
                             f"{'it' if len(changed) == 1 else 'them'}, or rerun with --force to rebuild {name}")
        if current and self.digests(list(record["files"])) == record["files"]:
            if getattr(self.local, "group", None) is None:
                print(f"  {name}: up to date (reused {', '.join(record['files']) or 'its record'})")
            else:
                self.local.reused.append(name)
            return record
        missing = [n for n in inputs if not self.path(n).is_file()]
        if missing:
            raise FileNotFoundError(f"stage {name} needs {', '.join(missing)} in {self.dir}, which it does not hold")
        self.say_reused()
        self.building = dict(stage=name, key=key, inputs=self.digests(sorted(set(inputs))))
        started = time.perf_counter()
        if remote and getattr(self.cfg, "ray", ""):
            print(f"  {name}: building as a Ray task")
            facts = self.build_remotely(build, inputs)
        else:
            facts = build()
        files = facts.pop("files")
        print(f"  {name}: made {', '.join(files) or 'its record'} in {time.perf_counter() - started:.0f} s")
        record = dict(key=key, inputs=self.digests(sorted(set(inputs))), files=self.digests(files), **facts)
        if hasattr(self.cfg, "precision"):  # how it ran (not what it is: not in the key)
            record["precision"] = self.cfg.precision
        if getattr(self.cfg, "compile", "off") == "on":
            record["compiled"] = True
        with self.locked():
            self.refresh()
            self.manifest["stages"][name] = record
            self.own_stages.add(name)
            write_json(self.manifest_path, self.manifest)
        return record

    def build_remotely(self, build: Callable[[], dict], inputs: Sequence[str]) -> dict:
        """build() as a Ray task (remote_build) on the stage's input files and resume state, sent by
        content; the files it made come back and are written here, each atomically."""
        cluster.connect(self.cfg.ray)
        resume = self.resume_path()
        sent = {n: self.path(n) for n in [*inputs, *([resume.name] if resume.is_file() else [])]}
        facts, made = cluster.call(remote_build, (self, build, cluster.ship(sent)), threads=self.cfg.threads,
                                   gpus=cluster.gpus_for(self.cfg.device))
        for name, content in made.items():
            nets.atomic_write(self.path(name), lambda f: f.write(content))
        resume.unlink(missing_ok=True)   # the stage is built: the state it resumed from has done its job
        return facts

    def side_by_side(self, *parts: Callable[[], object]) -> list:
        """Call each part (parts of the pipeline that need nothing of each other) and return their
        results: with --ray in threads of their own, so that their stages' tasks run at once
        (Ray schedules them as CPUs free up); else one after the other."""
        if not getattr(self.cfg, "ray", "") or len(parts) < 2:
            return [part() for part in parts]
        label = getattr(self.local, "group", None)

        def in_group(part: Callable[[], object]):   # each thread says its stages under the caller's group
            if label is None:
                return part()
            with self.group(label):
                return part()
        with ThreadPoolExecutor(len(parts)) as pool:
            futures = [pool.submit(in_group, part) for part in parts]
            return [future.result() for future in futures]   # the first failure is raised here

    @contextlib.contextmanager
    def group(self, label: str):
        """Stages checked inside are said together: those up to date in one line, "LABEL: up to date
        (reused FIRST .. LAST, N stages)", rather than a line each (a rerun of a whole run stays
        short); a stage that is built says its own lines, after the reused ones before it. One
        group per thread."""
        self.local.group, self.local.reused = label, []
        yield
        self.say_reused()
        self.local.group = None

    def say_reused(self) -> None:
        """The open group's up-to-date stages not yet said, in one line (before a stage is built or
        evaluated, and when the group ends)."""
        names = getattr(self.local, "reused", [])
        if names:
            span = names[0] if len(names) == 1 else f"{names[0]} .. {names[-1]}, {len(names)} stages"
            print(f"  {self.local.group}: up to date (reused {span})")
            self.local.reused = []

    def say(self, line: str) -> None:
        """Print a result line of the open group after its up-to-date stages, which come first."""
        self.say_reused()
        print(line)

    def header(self) -> str:
        """A command's first line about this run: the game, the folder and what the command starts from."""
        recorded = len(self.manifest["stages"])
        start = f"{recorded} stages recorded, each reused while up to date" if recorded else "a new run"
        resumable = sorted(p.name for p in self.dir.glob("*.state.pt"))
        if resumable:
            start += f"; a stage killed part-way resumes from {', '.join(resumable)}"
        return f"{self.game} run in {self.dir}: {start}"

    # ---- resuming a stage part-way

    def resume_path(self) -> Path:
        """Where the stage being built keeps its resume state: ``<stage>.state.pt``."""
        return self.path(f"{self.building['stage']}.state.pt")

    def load_resume(self) -> dict | None:
        """The resume state the stage being built saved, if it was saved under the same key and
        from the same input files; a stale one (other flags, a retrained input) is removed."""
        path = self.resume_path()
        if not path.exists():
            return None
        state = nets.load_plain(path, "resume state")
        if {k: state.get(k) for k in self.building} != self.building:
            print(f"  {self.building['stage']}: {path.name} was saved under other flags or inputs; starting afresh")
            path.unlink()
            return None
        return state

    def save_resume(self, state: dict) -> None:
        """Save the stage being built part-way (atomically), stamped with its key and inputs."""
        nets.atomic_write(self.resume_path(), lambda f: torch.save({**state, **self.building}, f))

    def save_progress(self, log_path: Path, history: list[dict], net: torch.nn.Module,
                      optimizer: torch.optim.Optimizer, iterations: int, seconds: float,
                      extra: dict | None = None, now: bool = False) -> None:
        """After each PPO iteration of the stage being built: its log (logs/*.csv), and every
        RESUME_EVERY iterations but the last (or ``now``) its resume state, with ``extra``'s entries."""
        nets.write_csv(log_path, history)
        if (now or len(history) % RESUME_EVERY == 0) and len(history) < iterations:
            self.save_resume(dict(net=net.state_dict(), optimizer=optimizer.state_dict(), history=history,
                                  seconds=seconds, **(extra or {})))

    def set_members(self, **members) -> None:
        with self.locked():
            self.refresh()
            self.manifest["members"].update(members)
            self.own_members.update(members)
            write_json(self.manifest_path, self.manifest)

    def members(self, name: str, made_by: str):
        with self.locked():
            self.refresh()
        if name not in self.manifest["members"]:
            raise FileNotFoundError(f"{self.dir} has no {name.replace('_', ' ')} in its manifest; run {made_by} first")
        return self.manifest["members"][name]

    def save(self) -> None:
        with self.locked():
            self.refresh()
            write_json(self.manifest_path, self.manifest)

    # ---- results and evaluations

    def results(self) -> dict:
        path = self.path("results.json")
        return read_json(path, "results file") if path.exists() else {}

    def write_results(self, section: str, data, merge: bool = False) -> bool:
        """Store ``data`` as results.json's ``section`` (``merge``: update the section's keys, keeping the
        others); the file is rewritten only if a value moved by more than RESULTS_TOLERANCE. True if written."""
        with self.locked():
            results = self.results()
            results[section] = {**results.get(section, {}), **data} if merge else data
            return write_json(self.path("results.json"), results, RESULTS_TOLERANCE)

    def stored_evaluations(self) -> dict:
        return read_json(self.evaluations_path, "evaluations file") if self.evaluations_path.exists() else {}

    def report(self, *names: str) -> str:
        """'wrote A; B unchanged in RUN_DIR': which files this command changed (see evaluate.report)."""
        return report(self.dir, names, self.before)


def remote_build(run: Run, build: Callable[[], dict], shipped: dict) -> tuple[dict, dict[str, bytes]]:
    """A stage's build() in a Ray task, in a scratch folder of the worker holding the files it was
    sent (``run`` and ``build``: the driver's, pickled; the run's folder becomes the scratch one).
    -> (build's facts, {name: bytes} of every file it wrote or changed but its resume state)."""
    with tempfile.TemporaryDirectory(prefix="hasp-stage-") as scratch:
        folder = cluster.unpack(shipped, Path(scratch))
        run.dir, run.manifest_path, run.evaluations_path = folder, folder / "manifest.json", folder / "evaluations.json"
        before = {p: nets.file_digest(p) for p in folder.rglob("*") if p.is_file()}
        facts = build()
        made = {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
                if p.is_file() and not p.name.endswith(".state.pt") and before.get(p) != nets.file_digest(p)}
    return facts, made


# =========================================================================== the stage command line


def stop_on_sigterm() -> None:
    """Make SIGTERM (kill, a job scheduler) end the process the way Ctrl-C does: each command's
    KeyboardInterrupt handler prints its one line, and files already saved stay whole."""
    def interrupt(*_):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, interrupt)


def stage_main(argv: Sequence[str] | None, stages: dict[str, Callable[[Run], None]], description: str,
               help_groups: Sequence[str] = ("run", "game", "training", "hasp", "evaluation", "figures"),
               existing: bool = False, subcommands: dict[str, str] | None = None) -> int:
    """Entry point of csp.py, hasp.py and plots.py.

    ``--help`` lists the flags of ``help_groups`` (those the script reads), for the game given or each game.
    ``--game NAME`` runs that game's stage; without it every game runs in order (rps, then
    generals), each with the flags it knows (a flag that no game knows is an error), after a line
    naming the game and the run (Run.header). User mistakes print one line and return 1; Ctrl-C
    prints one line and returns 130 (every file is written atomically, so what was saved is whole
    and a rerun resumes from it).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    top = argparse.ArgumentParser(add_help=False)
    top.add_argument("--game", choices=list(stages))
    known, rest = top.parse_known_args(argv)
    games = [known.game] if known.game else list(stages)
    parsers = {g: options.config_parser(CONFIGS[g], f"{description} ({g})", only_given=True, help_groups=help_groups)
               for g in games}
    for g, parser in parsers.items():
        parser.prog = f"{Path(sys.argv[0]).name} --game {g}"
        parser.usage = "%(prog)s [FLAGS]"  # the flags are listed below, by group
    if any(a in ("-h", "--help") for a in rest):
        script = Path(sys.argv[0]).name
        if not known.game:   # one screen: what the script does and where each game's flags are
            print(f"usage: {script} [--game {{{','.join(stages)}}}] [FLAGS]\n\n{description}\nWithout --game, "
                  f"every game runs in turn ({', '.join(stages)}), each with the flags it knows.\n")
            for name, what in (subcommands or {}).items():
                print(f"  {script} {name:<14} {what}")
            print("\nEach game's flags: " + ", ".join(f"{script} --game {g} --help" for g in stages))
            return 0
        parsers[known.game].print_help()   # its description first
        return 0
    parsed = {g: parsers[g].parse_known_args(rest) for g in games}
    unknown = set.intersection(*(set(a for a in extra if a.startswith("-")) for _, extra in parsed.values()))
    stray = [a for a in rest if not a.startswith("-") and all(a in extra for _, extra in parsed.values())]
    if unknown or stray or (known.game and parsed[known.game][1]):
        bad = sorted(unknown) or stray or parsed[known.game][1]
        parsers[games[0]].error(f"unrecognized arguments: {' '.join(bad)}")

    def body() -> None:
        for g in games:
            run = Run.open(CONFIGS[g], g, vars(parsed[g][0]), existing)
            print(run.header())
            stages[g](run)
    return guarded(body, "every file saved so far is complete; rerun the same command to resume")


USER_ERRORS = (FileNotFoundError, nets.CheckpointError, ValueError, cluster.RayError)  # a user's mistake: one line


def guarded(body: Callable[[], None], after_interrupt: str) -> int:
    """Run a command's body: 0 when it ends, 1 with one line for a user's mistake (USER_ERRORS), 130
    with ``interrupted: <after_interrupt>`` on Ctrl-C or SIGTERM (every file is written atomically, so
    what was saved is whole)."""
    stop_on_sigterm()
    try:
        body()
    except USER_ERRORS as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"interrupted: {after_interrupt}", file=sys.stderr)
        return 130
    return 0


def benchmark_main(config_cls, argv: Sequence[str] | None, description: str, run: Callable[[object], str],
                   subcommand: str = "") -> int:
    """Entry point of a resumable benchmark (learner.py, hasp.py bench): its flags, checked, then
    ``run(cfg)`` on --threads threads, whose summary line is printed. A user's mistake prints one
    line and returns 1; Ctrl-C one line and 130 (what was saved is whole: a rerun resumes)."""
    cfg = options.parse_config(config_cls, sys.argv[1:] if argv is None else argv, description,
                               prog=" ".join(filter(None, (Path(sys.argv[0]).name, subcommand))))

    def body() -> None:
        validate(cfg)
        torch.set_num_threads(cfg.threads)
        generals_env.set_threads(cfg.threads)
        print(run(cfg))
    return guarded(body, "the state saved last is complete; rerun the same command to resume")


def benchmark_sweep(config_cls, argv: Sequence[str] | None, description: str, run: Callable[[object], str],
                    inputs: Callable[[object], list[Path]], seed_flag: str = "--seed") -> int:
    """Entry point of a benchmark's sweep (hasp.py sweep, learner.py sweep): the arms (``--arm
    NAME=FLAGS``, repeated) times the seeds (``--seeds``, given as ``seed_flag``), each in
    ROOT/<NAME>_s<SEED> with the flags after ``--`` shared
    by all; each arm resumes or is skipped once finished, as its own benchmark command would. With
    --ray every arm and seed is a Ray task (benchmark_task: ``inputs(cfg)`` and the arm's folder
    sent by content, its folder sent back and written here as each ends), side by side."""
    argv = list(sys.argv[1:] if argv is None else argv)
    shared = argv[argv.index("--") + 1:] if "--" in argv else []
    parser = argparse.ArgumentParser(prog=f"{Path(sys.argv[0]).name} sweep", description=description + " Flags "
                                     "after -- go to every arm (the benchmark's own flags: bench --help).")
    parser.add_argument("--root", required=True, help="folder of the arms' folders, <NAME>_s<SEED> each")
    parser.add_argument("--arm", action="append", required=True, metavar="NAME=FLAGS",
                        help="an arm: its name and its flags in one argument, e.g. 'k4=--hasp-interval 4'")
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (default: 0,1,2)")
    parser.add_argument("--ray", nargs="?", const=cluster.default_address(), metavar="ADDRESS",
                        help="run the arms as Ray tasks side by side: alone, on a Ray of this machine's cores (or "
                             "the cluster in RAY_ADDRESS); with ADDRESS, on the cluster there")
    args = parser.parse_args(argv[:argv.index("--")] if "--" in argv else argv)
    try:
        seeds = [int(x) for x in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")
    jobs = []
    for arm in args.arm:
        name, _, flags = arm.partition("=")
        if not name or "/" in name:
            parser.error(f"--arm {arm!r}: give NAME=FLAGS, the name a folder name")
        jobs += [options.parse_config(config_cls, [*shared, *flags.split(), "--run-dir",
                                               str(Path(args.root) / f"{name}_s{seed}"), seed_flag, str(seed)],
                                  description) for seed in seeds]

    def body() -> None:
        for cfg in jobs:
            validate(cfg)
        if args.ray is None:
            for cfg in jobs:
                torch.set_num_threads(cfg.threads)
                generals_env.set_threads(cfg.threads)
                print(run(cfg), flush=True)
            return
        cluster.connect(args.ray)
        for cfg in jobs:
            for path in [*inputs(cfg), Path(cfg.run_dir)]:
                if path.is_absolute() or ".." in path.parts:
                    raise ValueError(f"--ray: {path} must lie under the current folder (a task rebuilds it there)")

        def one(cfg) -> str:
            folder = Path(cfg.run_dir)
            sent = {str(p): p for p in [*inputs(cfg), *(f for f in folder.rglob("*") if f.is_file())]
                    if not p.name.startswith(".")}
            summary, files = cluster.call(benchmark_task, (run, cfg, cluster.ship(sent)), threads=cfg.threads,
                                          gpus=cluster.gpus_for(cfg.device))
            for name, content in files.items():
                nets.atomic_write(name, lambda f: f.write(content))
            for stale in set(str(f) for f in folder.rglob("*") if f.is_file()) - set(files):
                Path(stale).unlink()   # what the arm removed when it ended (its resume state)
            print(summary, flush=True)
            return summary
        with ThreadPoolExecutor(len(jobs)) as pool:
            for future in [pool.submit(one, cfg) for cfg in jobs]:
                future.result()
    return guarded(body, "every arm's folder holds what it had saved; rerun the same command to resume")


def benchmark_task(run: Callable[[object], str], cfg, shipped: dict) -> tuple[str, dict[str, bytes]]:
    """One arm of a sweep in a Ray task: its files written in a scratch folder at their paths
    relative to the sweep's folder, run(cfg) there. -> (its summary, {path: bytes} of its folder)."""
    with tempfile.TemporaryDirectory(prefix="hasp-arm-") as scratch:
        cluster.unpack(shipped, Path(scratch))
        home = os.getcwd()
        os.chdir(scratch)   # a worker runs one task at a time: the arm's relative paths resolve here
        try:
            summary = run(cfg)
            folder = Path(cfg.run_dir)
            files = {str(f): f.read_bytes() for f in folder.rglob("*") if f.is_file() and not f.name.startswith(".")}
        finally:
            os.chdir(home)
    return summary, files


# =========================================================================== what benchmarks share


def milestones(text: str, flag_name: str) -> list[float]:
    try:
        return sorted(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ValueError(f"{flag_name} must be comma-separated numbers, got {text!r}") from None


class LearnerClock:
    """Training seconds (wall and this process's CPU) accumulated across resumes, evaluations excluded."""

    def __init__(self, wall: float = 0.0, cpu: float = 0.0):
        self.wall, self.cpu = wall, cpu
        self.resume()

    def resume(self) -> None:
        self.last_wall, self.last_cpu = time.perf_counter(), time.process_time()

    def tick(self) -> None:
        self.wall += time.perf_counter() - self.last_wall
        self.cpu += time.process_time() - self.last_cpu
        self.resume()

