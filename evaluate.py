"""The paper's evaluation protocol, the run directory every stage shares, and the evaluation CLI.

    python evaluate.py match A B --games N --seed S [--max-ticks T] [--gif PATH] [--json]
    python evaluate.py imitation CKPT --games N --seed S [--json]
    python evaluate.py curve --run-dir RUN_DIR [--games 200] [--json]

An agent spec is ``flobot``, ``random``, ``idle``, the path of any trained generals checkpoint
(a ConvPolicy such as ``runs/generals/csp_3.pt``, or a HASP high-level policy such as
``runs/generals/hasp_0.pt``, which brings the sub-policies it was trained over), or
``random-ens:RUN_DIR`` (a uniformly random sub-policy of that run every tick; ``random-ens-game:RUN_DIR``
draws one per game); ``greedy:PATH`` plays a
ConvPolicy's most likely action instead of sampling it.

``match`` plays N games of A against B on maps seeded by S, A in seat 0 in even-numbered
games, and prints A's side: wins, draws, losses, score = (wins + draws/2) / games, win rate and
mean reward in the paper's reward (+1 win, -1 loss, -0.005 every other tick; a game still
running at the tick cap is a draw); after Ctrl-C, those of the games that had ended, labelled as
partial. ``imitation`` plays N FloBot-vs-FloBot games and reports
how often the checkpoint's most likely action is the one FloBot executed, over both seats.
``curve`` measures the FloBot budget curve of a run (the BC warm start, then self-play seed 0
after each round) and writes it to the run's ``results.json``.

The rest of this file is the evaluation harness the stages share: agents from a spec, the one
game loop, match (sharded, with --ray as Ray tasks), an evaluation kept in a run (``cached``),
the measures of how an agent plays, and the tables of Tables 2-5. Imports the library and
pipeline.py (the run directory): never a stage.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import sys
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from scipy.optimize import linprog
from tqdm import tqdm

import cluster
import flobot
import generals_env
import nets
import pipeline
import ppo
import render
import rewards
import rps_env
from maps import make_map_spec
from pipeline import GeneralsConfig, Run, read_json, stop_on_sigterm, writable_folder, write_json
from replays import ReplayRecorder  # by name: in match, ``replays`` is the folder the games go to


# =========================================================================== agents from a spec

# Every agent spec, once: agent_factory builds them, and every command's --help lists them from here
AGENTS = {
    "flobot": "FloBot, the scripted bot of flobot.py",
    "random": "a random legal mover",
    "idle": "a player that never moves",
    "PATH.pt": "a generals checkpoint: a ConvPolicy, or a HASP checkpoint, which brings its sub-policies",
    "greedy:PATH.pt": "a ConvPolicy playing its most likely action instead of sampling",
    "random-ens:RUN_DIR": "a uniformly random sub-policy of the run every tick",
    "random-ens-game:RUN_DIR": "one random sub-policy of the run per game",
    "py:FILE.py:CLASS": "your own bot, CLASS(n_envs, seats) from FILE.py (or py:MODULE:CLASS), a generals_env.Agent "
                        "(docs/own_bot.md); only where named on the command line",
}
AGENT_SPECS = "; ".join(f"{spec} ({what})" for spec, what in AGENTS.items())
SCRIPTED = ("flobot", "random", "idle")
PYTHON_PREFIX = "py:"   # an agent whose code is the user's own: never taken from the network
RANDOM_ENSEMBLES = {"random-ens:": 1, "random-ens-game:": 0}  # spec prefix -> ticks a pick lasts (0: the game)
AgentFactory = Callable[[int, np.ndarray], ppo.Agent]  # (n_envs, seats) -> Agent


def random_ensemble_files(spec: str) -> list[Path]:
    run_dir = Path(spec.split(":", 1)[1])
    manifest = run_dir / "manifest.json"
    if not manifest.is_file():
        raise FileNotFoundError(f"agent {spec!r}: {manifest} does not exist")
    subs = read_json(manifest, "run manifest").get("members", {}).get("sub_policies")
    if not subs:
        raise FileNotFoundError(f"agent {spec!r}: {manifest} lists no sub-policies; run csp.py first")
    return [run_dir / name for name in subs]


def hasp_sub_policy_files(path: Path, metadata: dict) -> list[Path]:
    """The sub-policies of a HASP checkpoint (named relative to its folder), checked by digest."""
    files = [path.parent / name for name in metadata.get("sub_policies", [])]
    if not files:
        raise nets.CheckpointError(f"checkpoint {path} is a MetaPolicy without its list of sub-policies")
    for f, digest in zip(files, metadata["sub_policy_sha256"]):
        if not f.is_file():
            raise FileNotFoundError(f"HASP checkpoint {path} needs its sub-policy {f}, which does not exist")
        if nets.file_digest(f) != digest:
            raise nets.CheckpointError(f"HASP checkpoint {path}: its sub-policy {f} changed after HASP was trained")
    return files


def python_agent(spec: str) -> type:
    """The class a ``py:FILE.py:CLASS`` or ``py:MODULE:CLASS`` spec names, once it is known to be a
    generals_env.Agent (its code runs here: only for a spec given on the command line)."""
    source, _, name = spec.removeprefix(PYTHON_PREFIX).rpartition(":")
    if not source or not name:
        raise ValueError(f"agent {spec!r}: write py:FILE.py:CLASS or py:MODULE:CLASS")
    if source.endswith(".py"):
        if not Path(source).is_file():
            raise FileNotFoundError(f"agent {spec!r}: no file {source}")
        module_spec = importlib.util.spec_from_file_location(f"agent_{Path(source).stem}", source)
        module = importlib.util.module_from_spec(module_spec)
        module_spec.loader.exec_module(module)
    else:
        try:
            module = importlib.import_module(source)
        except ModuleNotFoundError:
            raise ValueError(f"agent {spec!r}: no module {source} to import (a file needs its .py)") from None
    cls = getattr(module, name, None)
    if not (isinstance(cls, type) and issubclass(cls, generals_env.Agent)):
        raise ValueError(f"agent {spec!r}: {source} has no class {name} deriving from generals_env.Agent")
    return cls


def spec_files(spec: str) -> list[Path]:
    """The checkpoint files an agent spec plays with (for the digests of an evaluation)."""
    spec = spec.removeprefix("greedy:")
    if spec in SCRIPTED:
        return []
    if spec.startswith(PYTHON_PREFIX):   # its source file, where it has one
        source = spec.removeprefix(PYTHON_PREFIX).rpartition(":")[0]
        return [Path(source)] if source.endswith(".py") else []
    if spec.startswith(tuple(RANDOM_ENSEMBLES)):
        return random_ensemble_files(spec)
    net, metadata = nets.load_checkpoint(check_spec(spec))
    return [Path(spec)] + (hasp_sub_policy_files(Path(spec), metadata) if type(net).__name__ in nets.HIGH_LEVEL
                           else [])


def check_spec(spec: str) -> Path:
    """A checkpoint spec's path; one that lives in a run directory must still be the file its run
    recorded (a checkpoint saved before checkpoints carried their weights' digest is checked so)."""
    path = Path(spec)
    if path.suffix != ".pt":
        raise ValueError(f"unknown agent {spec!r}: choose {', '.join(AGENTS)}")
    manifest = path.parent / "manifest.json"
    if path.is_file() and manifest.is_file():
        stages = read_json(manifest, "run manifest").get("stages", {})
        recorded = next((r["files"][path.name] for r in stages.values() if path.name in r.get("files", {})), None)
        if recorded is not None and recorded != nets.file_digest(path):
            raise nets.CheckpointError(f"checkpoint {path} differs from the file its run recorded ({manifest}): it "
                                       f"changed or is corrupt")
    return path


def agent_factory(spec: str, device: str = "cpu", seed: int = 0, precision: str = "fp32") -> AgentFactory:
    """(n_envs, seats) -> Agent for an agent spec (see the module docstring); ``seed`` seeds the
    random mover and Random-Ens, ``precision`` the networks' passes. Checkpoints are loaded once, here.
    ``.channels`` of the factory: the planes its networks read (0 for a scripted agent)."""
    greedy = spec.startswith("greedy:")
    spec = spec.removeprefix("greedy:")
    scripted = {"flobot": lambda n, seats: flobot.FloBotAgent(n, seats),
                "idle": lambda n, seats: flobot.IdleAgent(n, seats),
                "random": lambda n, seats: flobot.RandomAgent(n, seats, seed=seed)}
    if greedy and (spec in scripted or spec.startswith((PYTHON_PREFIX, *RANDOM_ENSEMBLES))):
        raise ValueError(f"agent greedy:{spec}: greedy: plays a ConvPolicy checkpoint's most likely action; "
                         f"{spec} is not one")
    if spec in scripted:
        make, networks = scripted[spec], []
    elif spec.startswith(PYTHON_PREFIX):
        cls = python_agent(spec)
        make, networks = (lambda n, seats: cls(n, seats)), []
    elif spec.startswith(tuple(RANDOM_ENSEMBLES)):
        bank = nets.SubPolicyBank([nets.load_checkpoint(f, "ConvPolicy")[0] for f in random_ensemble_files(spec)],
                                 device, precision)
        interval = RANDOM_ENSEMBLES[spec.split(":", 1)[0] + ":"]
        make, networks = (lambda n, seats: nets.HASPAgent(None, bank, n, seats, device, seed=seed,
                                                         interval=interval)), bank.nets
    else:
        path = check_spec(spec)
        net, metadata = nets.load_checkpoint(path, device=device)
        if type(net).__name__ in nets.HIGH_LEVEL:
            if greedy:
                raise ValueError(f"agent greedy:{spec}: greedy: plays a ConvPolicy's most likely action; {spec} is "
                                 f"a HASP checkpoint (play it as {spec}: its sub-policies sample)")
            subs = hasp_sub_policy_files(path, metadata)
            bank = nets.SubPolicyBank([nets.load_checkpoint(f, "ConvPolicy")[0] for f in subs], device, precision)
            interval = metadata.get("interval", 1)  # HASP checkpoints made before the interval picked every tick
            make = lambda n, seats: nets.HASPAgent(net, bank, n, seats, device, seed=seed, interval=interval)  # noqa: E731
            networks = [*bank.nets] + ([net] if "in_channels" in net.kwargs else [])
        elif type(net).__name__ == "ConvPolicy":
            make, networks = (lambda n, seats: nets.PolicyAgent(net, n, seats, device, greedy, precision)), [net]
        else:
            raise nets.CheckpointError(f"checkpoint {path} holds a {type(net).__name__}, not a generals agent")
    make.channels = max((n.kwargs["in_channels"] for n in networks), default=0)  # the planes its networks read
    return make


# =========================================================================== the game loop

StepHook = Callable[[generals_env.GeneralsEnv, np.ndarray, dict, np.ndarray, np.ndarray], None]


def play(env: generals_env.GeneralsEnv, agents: Sequence[ppo.Agent], step_penalty: float = 0.005,
         on_step: StepHook | None = None, on_ended: Callable[[int], None] | None = None,
         recorder: ReplayRecorder | None = None) -> dict:
    """Play every game of ``env`` (built with autoreset=False) to its end: the one game loop of
    every evaluation, demonstration and figure.

    ``agents`` together cover every seat. ``on_step(env, obs, info, actions, active)`` sees each
    tick before its actions (n_envs, n_players) are executed; ``on_ended(k)`` hears that k more games
    ended (a progress bar); ``recorder`` keeps every game as a replay. Returns per game: winner (n,)
    (-1: a draw at the tick cap), ticks (n,), terminated (n,) bool (ended by a capture) and
    reward (n, n_players), the paper's reward summed over the game. Ctrl-C raises GamesInterrupted,
    which holds the games that had ended.
    """
    n = env.n_envs
    reward_sum = np.zeros((n, env.n_players))
    winner, ticks, terminated_at = np.full(n, -1), np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool)
    final = np.zeros(n, dtype=bool)  # the games whose whole result (and replay) is stored: what an interrupt keeps
    obs, info = env.reset()
    try:
        while info["active"].any():
            active = info["active"]
            actions = np.full((n, env.n_players), env.pass_action, dtype=np.int64)
            for agent in agents:
                agent.place(agent.act(env, obs, info["action_mask"], active), actions)
            if on_step is not None:
                on_step(env, obs, info, actions, active)
            if recorder is not None:
                recorder.before(env)
            obs, reward, terminated, truncated, info = env.step(actions)
            if recorder is not None:
                recorder.after(env, actions, info, active)
            reward_sum += np.where(active[:, None], np.where(terminated[:, None], reward, -step_penalty), 0.0)
            ended = (terminated | truncated) & active
            winner[ended], ticks[ended], terminated_at[ended] = info["winner"][ended], info["episode_ticks"][ended], \
                terminated[ended]
            final |= ended
            for agent in agents:
                agent.games_ended(ended)
            if on_ended is not None and ended.any():
                on_ended(int(ended.sum()))
    except KeyboardInterrupt:
        raise GamesInterrupted(dict(winner=winner, ticks=ticks, terminated=terminated_at, reward=reward_sum,
                                    ended=final)) from None
    return dict(winner=winner, ticks=ticks, terminated=terminated_at, reward=reward_sum)


class GamesInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM, see stop_on_sigterm) while ``play`` ran: ``games`` is play's result so far,
    with ``ended`` (n,) bool marking the games whose result is final."""

    def __init__(self, games: dict):
        super().__init__()
        self.games = games


def maps(n: int, seed: int, first: int, max_ticks: int, preset: str | None = None,
         memory: bool = False) -> generals_env.GeneralsEnv:
    """Games first..first+n-1 of the evaluation maps of ``seed`` (12x12 as in the paper, or a
    ``generals_env`` preset such as ``1v1``): every pair evaluated with the same seed meets the
    same maps. ``memory``: observations with the memory planes too (the maps are the same)."""
    extra = {} if preset is None else dict(preset=preset)
    return generals_env.GeneralsEnv(n, max_ticks=max_ticks, seed=seed * 100003 + first, autoreset=False,
                                    memory=memory, **extra)


def needs_memory(*channels: int) -> bool:
    """Whether a network reading this many planes needs the memory planes beside the classic ones."""
    return max(channels, default=0) > generals_env.N_CHANNELS


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95% Wilson score interval for k successes out of n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, float(c - h)), min(1.0, float(c + h)))


def half_width(x: np.ndarray) -> float:
    """95% normal half-width of the mean of x."""
    return float(1.96 * x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


MATCH_SHARD = 100  # games per shard of a match: each plays from seeds of its own, wherever it runs


def match(a: str, b: str, games: int, seed: int, max_ticks: int = 400, step_penalty: float = 0.005,
          device: str = "cpu", batch: int = MATCH_SHARD, progress: bool = False, desc: str | None = None,
          gif: str | Path | None = None, preset: str | None = None, precision: str = "fp32",
          replays: str | Path | None = None, ray: str | None = None) -> dict:
    """The paper's evaluation: ``games`` games of agent spec A against B on the maps of ``seed``,
    A in seat 0 in even-numbered games (``preset``: real map sizes, e.g. ``1v1``). Returns A's
    side: games, wins, draws, losses, score = (wins + draws/2)/games with a 95% half-width, win
    rate with its 95% Wilson interval, mean reward (the paper's) with a 95% half-width, mean game
    length, and for a HASP A the share of ticks on which it picked each sub-policy. ``gif``: game
    0 as an animated GIF, captioned. ``replays``: a folder that gets every game as a server replay,
    ``<seed>_<game>.gioreplay``, with the agents' names as usernames. The games are played in
    shards of ``batch`` (play_shard); ``ray``: as Ray tasks side by side (cluster.py: ``local`` or
    a cluster's address), with the same result. Ctrl-C raises MatchInterrupted, with the result
    over the games that had ended (their replays saved)."""
    if games < 1:
        raise ValueError(f"--games must be at least 1, got {games}")
    make_map_spec(preset, None, None, np.random.default_rng(0))  # an unknown preset fails here
    if seed < 0:
        raise ValueError(f"--seed must be at least 0, got {seed}")
    if gif is not None and Path(gif).is_dir():
        raise ValueError(f"--gif {gif}: that is a folder; name the file to write, e.g. {Path(gif) / 'game.gif'}")
    if gif is not None and not Path(gif).resolve().parent.is_dir():
        raise ValueError(f"--gif {gif}: folder {Path(gif).resolve().parent} does not exist")
    if gif is not None:
        writable_folder(Path(gif).resolve().parent, "--gif", make=False)
    if gif is not None and ray is not None:
        raise ValueError("--gif draws game 0 in this process: leave out --ray or --gif")
    if ray is not None and any(spec.startswith(PYTHON_PREFIX) for spec in (a, b)):
        raise ValueError("a py: agent plays in this process: leave out --ray")
    if replays is not None:  # a folder it cannot write fails here, before the first game
        writable_folder(replays, "--replays")
    make_a, make_b = agent_factory(a, device, seed, precision), agent_factory(b, device, seed, precision)
    shards = [(first, min(batch, games - first)) for first in range(0, games, batch)]
    game = dict(seed=seed, max_ticks=max_ticks, step_penalty=step_penalty, preset=preset,
                record=replays is not None)
    tally = MatchTally(games, replays, seed, [agent_name(a), agent_name(b)])
    if ray is not None:   # an unreachable cluster fails here, before the progress bar
        cluster.connect(ray)
    bar = tqdm(total=games, desc=desc, disable=not progress, leave=False, unit="game")
    try:
        if ray is None:
            for first, n in shards:
                frames = (lambda env, agent_a: GifRecorder(env, a, b, agent_a)) if gif is not None and first == 0 \
                    else None
                shard = play_shard(make_a, make_b, first, n, **game, on_ended=bar.update, gif=frames, tally=tally)
                if shard["frames"] is not None:
                    shard["frames"].save(gif, shard["out"])
        else:
            agents = [(prefix, name, cluster.ship(files)) for prefix, name, files in map(spec_shipment, (a, b))]
            for (first, n), shard in zip(shards, cluster.ordered(play_remote_shard, [
                    (agents, device, precision, first, n, game) for first, n in shards],
                    gpus=cluster.gpus_for(device))):
                tally.add_shard(shard)
                bar.update(n)
    except KeyboardInterrupt:
        raise MatchInterrupted(tally.result(), games) from None
    else:
        bar.refresh()   # the last shard's games drawn too, even within tqdm's redraw interval
    finally:
        bar.close()
    return tally.result()


def play_shard(make_a: AgentFactory, make_b: AgentFactory, first: int, n: int, seed: int, max_ticks: int,
               step_penalty: float, preset: str | None, record: bool, on_ended: Callable[[int], None] | None = None,
               gif: Callable | None = None, tally: "MatchTally | None" = None) -> dict:
    """Games first..first+n-1 of a match of seed ``seed`` (see match): their maps (``maps``), A's
    seats, and torch's sampling seeded from the seed and ``first``, so a shard plays the same games
    in any process. Returns play's ``out``, ``seat_a``, the ``recorder`` (its replays, if
    ``record``), a HASP A's ``choices`` and ``frames`` (``gif(env, agent_a)``'s recorder, if given).
    ``tally``: the shard is added to it, and after Ctrl-C so are its games that had ended."""
    torch.manual_seed(seed * 100003 + first)
    env = maps(n, seed, first, max_ticks, preset, memory=needs_memory(make_a.channels, make_b.channels))
    seat_a = (first + np.arange(n)) % 2
    agent_a, agent_b = make_a(n, seat_a[:, None]), make_b(n, (1 - seat_a)[:, None])
    frames = gif(env, agent_a) if gif is not None else None
    recorder = ReplayRecorder() if record else None
    shard = dict(first=first, seat_a=seat_a, recorder=recorder, frames=frames, choices=None)
    try:
        shard["out"] = play(env, [agent_a, agent_b], step_penalty, on_step=frames, on_ended=on_ended,
                            recorder=recorder)
    except GamesInterrupted as stop:  # the shard's games that had ended count, and keep their replays
        if tally is not None:
            tally.add_shard({**shard, "out": stop.games}, ended=stop.games["ended"])
        raise
    if isinstance(agent_a, nets.HASPAgent):
        shard["choices"] = agent_a.choices
    if tally is not None:
        tally.add_shard(shard)
    return shard


def spec_shipment(spec: str) -> tuple[str, str, dict[str, Path]]:
    """An agent spec as a Ray worker rebuilds it: (prefix, name, {file name: path}), the files being
    those the spec reads (spec_files) named relative to one folder; on the worker, the spec is
    ``prefix + str(folder / name)`` once the files are written in a folder there (cluster.unpack)."""
    bare = spec.removeprefix("greedy:")
    prefix = spec[:len(spec) - len(bare)]
    if bare in SCRIPTED:
        return spec, "", {}
    if bare.startswith(tuple(RANDOM_ENSEMBLES)):
        kind, folder = bare.split(":", 1)
        return f"{prefix}{kind}:", "", {"manifest.json": Path(folder) / "manifest.json",
                                         **{str(p.relative_to(folder)): p for p in random_ensemble_files(bare)}}
    path = Path(bare)
    return prefix, path.name, {str(f.relative_to(path.parent)): f for f in spec_files(bare)}


def play_remote_shard(agents: list[tuple[str, str, dict]], device: str, precision: str, first: int, n: int,
                      game: dict) -> dict:
    """play_shard in a Ray worker, A and B (spec_shipment's prefix, name and shipped files) built
    there from the files they were sent: plain data back."""
    specs = [prefix + str(cluster.unpack(files) / name) if files else prefix for prefix, name, files in agents]
    make_a, make_b = (agent_factory(spec, device, game["seed"], precision) for spec in specs)
    return {k: v for k, v in play_shard(make_a, make_b, first, n, **game).items() if k != "frames"}


class MatchTally:
    """A's side of each game of a match whose result is final, kept as the batches come in (with
    the games' replays, when a folder is given): what match reports, whole or after Ctrl-C."""

    def __init__(self, games: int, replays: str | Path | None, seed: int, names: list):
        self.scores, self.rewards, self.lengths = np.zeros(games), np.zeros(games), np.zeros(games, dtype=np.int64)
        self.final = np.zeros(games, dtype=bool)
        self.replays, self.seed, self.names = replays, seed, names
        self.choices = None  # a HASP A's picks per sub-policy, over its finished batches

    def add_shard(self, shard: dict, ended: np.ndarray | None = None) -> None:
        """The games of a shard (play_shard's result) marked in ``ended`` (default: all of them)."""
        first, seat_a, out, recorder = shard["first"], shard["seat_a"], shard["out"], shard["recorder"]
        ended = np.ones(len(seat_a), dtype=bool) if ended is None else ended
        if recorder is not None:
            save_replays(recorder, self.replays, self.seed, first, self.names, seat_a, ended)
        e = np.flatnonzero(ended)
        winner, seat = out["winner"][e], seat_a[e]
        self.rewards[first + e], self.lengths[first + e] = out["reward"][e, seat], out["ticks"][e]
        self.scores[first + e] = np.where(winner == seat, 1.0, np.where(winner < 0, 0.5, 0.0))
        self.final[first + e] = True
        if shard["choices"] is not None and ended.all():
            self.choices = shard["choices"] if self.choices is None else self.choices + shard["choices"]

    def result(self) -> dict | None:
        """A's side over the final games (see match); None before any has ended."""
        games = int(self.final.sum())
        if games == 0:
            return None
        scores, rewards, lengths = self.scores[self.final], self.rewards[self.final], self.lengths[self.final]
        wins, draws = int((scores == 1).sum()), int((scores == 0.5).sum())
        result = dict(games=games, wins=wins, draws=draws, losses=games - wins - draws, score=float(scores.mean()),
                      score_ci=half_width(scores), win_rate=wins / games, win_ci=list(wilson(wins, games)),
                      mean_reward=float(rewards.mean()), reward_ci=half_width(rewards),
                      mean_ticks=float(lengths.mean()))
        if self.choices is not None:
            result["choices"] = (self.choices / self.choices.sum()).tolist()
        return result


class MatchInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) during match: ``result`` is A's side over the games that had ended (None if
    none had) out of the ``games`` asked for; those games' replays are saved."""

    def __init__(self, result: dict | None, games: int):
        super().__init__()
        self.result, self.games = result, games


def agent_name(spec: str) -> str:
    """An agent spec as a player's name: a checkpoint's file stem, else the spec itself."""
    return Path(spec).stem if spec.endswith(".pt") else spec


def save_replays(recorder: ReplayRecorder, folder, seed: int, first: int, names: list,
                 seat_a: np.ndarray, ended: np.ndarray) -> None:
    """The games of a match batch marked in ``ended`` as ``<seed>_<game>.gioreplay`` (A in seat 0 in even games)."""
    Path(folder).mkdir(parents=True, exist_ok=True)
    for e in np.flatnonzero(ended):
        replay_id = f"{seed}_{first + e:04d}"
        usernames = names if seat_a[e] == 0 else names[::-1]
        text = json.dumps(recorder.replay(e, usernames, replay_id)).encode()
        nets.atomic_write(Path(folder) / f"{replay_id}.gioreplay", lambda f: f.write(text))


COLOUR_NAMES = ("red", "blue")  # render.render_rgb's colours of seats 0 and 1


class GifRecorder:
    """Frames of game 0 for match --gif (A plays seat 0 there): the board every ``every`` ticks,
    captioned with which colour is which agent and, for HASP, the sub-policy acting; the last
    frame, held for a second, says who won."""

    def __init__(self, env, a: str, b: str, agent_a: ppo.Agent, every: int = 2):
        self.env, self.agent_a, self.every, self.frames = env, agent_a, every, []
        self.names = [agent_name(a), agent_name(b)]

    def caption(self) -> str:
        acting = ""
        if isinstance(self.agent_a, nets.HASPAgent) and self.agent_a.last_choice[0] >= 0:
            acting = f" playing csp_{self.agent_a.last_choice[0]}"
        return f"{COLOUR_NAMES[0]}: {self.names[0]}{acting}\n{COLOUR_NAMES[1]}: {self.names[1]}"

    def frame(self, note: str = "playing") -> np.ndarray:
        env = self.env  # without autoreset an ended game keeps its last board
        board = dict(kind=env.kind[0], owner=env.owner[0], army=env.army[0], tick=int(env.tick[0]))
        return render.render_rgb(board, caption=f"{self.caption()}\n{note}")  # same height every frame

    def __call__(self, env, obs, info, actions, active) -> None:
        if active[0] and env.tick[0] % self.every == 0:
            self.frames.append(self.frame())

    def save(self, path, out: dict) -> None:
        winner = int(out["winner"][0])
        note = "a draw at the tick cap" if winner < 0 else f"{self.names[winner]} ({COLOUR_NAMES[winner]}) won"
        render.save_gif(self.frames + [self.frame(note)] * 12, str(path), fps=12)


IMITATION_OPPONENTS = ("flobot", "random")


def imitation(checkpoint: str, games: int, seed: int, max_ticks: int = 400, device: str = "cpu",
              batch: int = 100, progress: bool = False, precision: str = "fp32", against: str = "flobot") -> dict:
    """How well a checkpoint imitates FloBot: ``games`` games on the maps of ``seed``, FloBot
    against FloBot (both seats scored) or ``against="random"``, FloBot against the random mover
    (FloBot's seat scored, seats alternated); on every tick of every running game, whether the
    checkpoint's most likely legal action equals the action FloBot executed (a pass included).
    Returns accuracy, samples, and the accuracy on the ticks where FloBot moved
    (``move_accuracy``, ``moves``)."""
    if games < 1:
        raise ValueError(f"--games must be at least 1, got {games}")
    if seed < 0:
        raise ValueError(f"--seed must be at least 0, got {seed}")
    if against not in IMITATION_OPPONENTS:
        raise ValueError(f"--against must be one of {', '.join(IMITATION_OPPONENTS)}, got {against!r}")
    if Path(checkpoint).suffix != ".pt":
        raise ValueError(f"imitation scores a ConvPolicy checkpoint (.pt) against FloBot's actions, got {checkpoint!r}")
    net, _ = nets.load_checkpoint(checkpoint, expected_class="ConvPolicy", device=device)
    net.eval()
    memory = needs_memory(net.kwargs["in_channels"])
    counts = dict(samples=0, correct=0, moves=0, correct_moves=0)

    @torch.no_grad()
    def score(env, obs, info, actions, active):
        games_now = np.flatnonzero(active)
        scored = flobot_seats[games_now]  # (g, seats scored)
        o = torch.as_tensor(obs[games_now[:, None], scored].reshape(-1, *obs.shape[2:]), device=device)
        m = torch.as_tensor(info["action_mask"][games_now[:, None], scored].reshape(len(o), -1), device=device)
        rows = torch.as_tensor((games_now[:, None] * 2 + scored).reshape(-1), device=device)  # a recurrent net's
        with nets.autocast(precision, device):
            logits, _, after = nets.policy_step(net, o, None if net_memory is None else net_memory[rows])
        if after is not None:
            net_memory[rows] = after.float()
        predicted = nets.masked_log_probs(logits, m).argmax(-1).cpu().numpy()
        executed = actions[games_now[:, None], scored].reshape(-1)
        moved = executed != env.pass_action
        counts["samples"] += len(executed)
        counts["correct"] += int((predicted == executed).sum())
        counts["moves"] += int(moved.sum())
        counts["correct_moves"] += int((predicted == executed)[moved].sum())

    for first in tqdm(range(0, games, batch), desc="imitation", disable=not progress, leave=False):
        n = min(batch, games - first)
        if against == "flobot":
            flobot_seats = np.tile([0, 1], (n, 1))
            players = [flobot.FloBotAgent(n, (0, 1))]
        else:
            flobot_seats = ((first + np.arange(n)) % 2)[:, None]
            players = [flobot.FloBotAgent(n, flobot_seats), flobot.RandomAgent(n, 1 - flobot_seats, seed=seed + first)]
        # memory of each (game, seat) it follows; the games of a batch do not restart
        net_memory = torch.zeros(n * 2, nets.memory_size(net), device=device) if nets.memory_size(net) else None
        play(maps(n, seed, first, max_ticks, memory=memory), players, on_step=score)
    return dict(accuracy=counts["correct"] / counts["samples"], samples=counts["samples"],
                move_accuracy=counts["correct_moves"] / max(counts["moves"], 1), moves=counts["moves"])


def land_shares(spec: str, games: int, seed: int, max_ticks: int = 400, device: str = "cpu",
                batch: int = 500, precision: str = "fp32") -> dict:
    """Where an agent expands: the share of its land in each half of the board (left, right, top,
    bottom) over every tick of games it plays against itself (both seats); style_stats' land."""
    return style_stats(spec, games, seed, max_ticks, device, batch, precision)["land"]


def style_stats(spec: str, games: int, seed: int, max_ticks: int = 400, device: str = "cpu",
                batch: int = 500, precision: str = "fp32") -> dict:
    """How an agent plays, over games against itself (both seats; the maps of ``seed``):
    land: the share of its land in each half of the board (left, right, top, bottom) over every tick;
    cities: the cities a seat holds (its general excluded), mean over seats and ticks;
    first_contact: the first tick on which the two players' lands touch (4-adjacent), mean over the
    games where they did, and contact_share, the share of games where they did."""
    make = agent_factory(spec, device, seed, precision)
    totals, counts = dict.fromkeys(("left", "right", "top", "bottom"), 0.0), dict(land=0, cities=0, seat_ticks=0)
    contacts = []  # per batch: (n,) the tick of first contact, -1 while none
    torch.manual_seed(seed)

    def count(env, obs, info, actions, active):
        top = rewards.region_mask("top", env.height, env.width)
        halves = dict(left=rewards.region_mask("left", env.height, env.width),
                      right=rewards.region_mask("right", env.height, env.width), top=top, bottom=~top)
        owner = env.owner[active]
        owned = owner >= 0  # both seats are the agent: all owned land is its land
        counts["land"] += owned.sum()
        for name, mask in halves.items():
            totals[name] += (owned & mask).sum()
        counts["cities"] += (owned & (env.kind[active] == generals_env.CITY)).sum()
        counts["seat_ticks"] += env.n_players * int(active.sum())
        touching = (rewards.near(env.owner == 0) & (env.owner == 1)).any(axis=(1, 2))
        first = contacts[-1]
        first[active & touching & (first < 0)] = env.tick[active & touching & (first < 0)]

    for first in range(0, games, batch):
        n = min(batch, games - first)
        contacts.append(np.full(n, -1, dtype=np.int64))
        play(maps(n, seed, first, max_ticks, memory=needs_memory(make.channels)), [make(n, 0), make(n, 1)], on_step=count)
    contact = np.concatenate(contacts)
    met = contact[contact >= 0]
    return dict(land={name: float(total / counts["land"]) for name, total in totals.items()},
                cities=float(counts["cities"] / counts["seat_ticks"]),
                first_contact=float(met.mean()) if len(met) else float("nan"), contact_share=float(len(met) / games))


def probe_states(sub_policies: Sequence[str], n_states: int, seed: int, max_ticks: int = 400) -> np.ndarray:
    """A fixed, seeded set of game states for the t-SNE: games between uniformly random
    sub-policies (Random-Ens in both seats), seat 0's observation at a random tick in 20-149 (or
    the game's last, if it ended before). Returns (n_states, C, H, W) int16."""
    rng = np.random.default_rng(seed)
    take_at = rng.integers(20, 150, size=n_states)
    bank = nets.SubPolicyBank([nets.load_checkpoint(f, "ConvPolicy")[0] for f in sub_policies])
    memory = needs_memory(*(net.kwargs["in_channels"] for net in bank.nets))
    env = generals_env.GeneralsEnv(n_states, max_ticks=min(max_ticks, int(take_at.max()) + 1), seed=seed,
                                   autoreset=False, memory=memory)
    probes = np.zeros((n_states, env.n_channels, env.height, env.width), dtype=generals_env.OBS_DTYPE)

    def keep(env, obs, info, actions, active):
        now = active & (env.tick <= take_at)
        probes[now] = obs[now, 0]

    torch.manual_seed(seed)
    play(env, [nets.HASPAgent(None, bank, n_states, seat, seed=seed + seat) for seat in (0, 1)], on_step=keep)
    return probes


@torch.no_grad()
def tsne_inputs(sub_policies: Sequence[str], probes: np.ndarray, n_points: int) -> np.ndarray:
    """(n_sub_policies, n_points, D) float32: each sub-policy's action distributions on each of
    ``n_points`` groups of probe states, flattened (the points of the t-SNE figure). A recurrent
    sub-policy sees each probe state with a fresh memory, as if the game began there."""
    groups = np.array_split(np.arange(len(probes)), n_points)
    size = min(len(g) for g in groups)  # equal lengths: t-SNE needs one dimension for all points
    points = []
    for f in sub_policies:
        net = nets.load_checkpoint(f, "ConvPolicy")[0].eval()
        probs = torch.softmax(nets.policy_step(net, torch.as_tensor(probes))[0], dim=-1).numpy()
        points.append([probs[g[:size]].reshape(-1) for g in groups])
    return np.asarray(points, dtype=np.float32)


def describe(result: dict) -> str:
    """A match result in one line; each +- is a 95% interval's half-width (none for a single game)."""
    if result["games"] < 2:
        return (f"score {result['score']:.1%} (W/D/L {result['wins']}/{result['draws']}/{result['losses']}), "
                f"reward {result['mean_reward']:+.3f}, {result['mean_ticks']:.0f} ticks (one game: no interval)")
    return (f"score {result['score']:.1%} +- {result['score_ci']:.1%} "
            f"(W/D/L {result['wins']}/{result['draws']}/{result['losses']}), "
            f"reward {result['mean_reward']:+.3f} +- {result['reward_ci']:.3f}, {result['mean_ticks']:.0f} ticks "
            f"(+-: 95% intervals)")



def cached(run: Run, name: str, a: str, b: str, games: int, seed: int, desc: str | None = None) -> dict:
    """match(a, b) for a stage of ``run``, kept in its evaluations.json under ``name``: checkpoint specs
    relative to the run directory (``random-ens`` and ``random-ens-game``: over the run's sub-policies);
    a stored evaluation of the same agents (by digest), seed and game settings, with at least as many
    games, is reused, and a smaller one never replaces it."""
    resolved = [str(run.path(s)) if s.endswith(".pt") else f"{s}:{run.dir}" if f"{s}:" in RANDOM_ENSEMBLES
                else s for s in (a, b)]
    inputs = {}
    for spec in resolved:
        if spec.endswith(".pt") and not Path(spec).is_file() and run.recorded_digest(spec):
            # a checkpoint left out of the tree (an ablation arm's): its stored results still count
            inputs[str(Path(spec).relative_to(run.dir))] = run.recorded_digest(spec)
            continue
        inputs.update({str(p.relative_to(run.dir) if p.is_relative_to(run.dir) else p): nets.file_digest(p)
                       for p in spec_files(spec)})
    settings = dict(a=a, b=b, inputs=inputs, seed=seed, max_ticks=run.cfg.max_ticks,
                    step_penalty=run.cfg.step_penalty)
    run.evaluations = run.stored_evaluations()  # with what another command on this run may have added
    stored = run.evaluations.get(name)
    if stored is not None and {k: stored.get(k) for k in settings} == settings and stored["games"] >= games:
        return stored
    run.say_reused()
    result = match(*resolved, games=games, seed=seed, max_ticks=run.cfg.max_ticks,
                   step_penalty=run.cfg.step_penalty, device=run.cfg.device,
                   progress=run.cfg.progress, desc=desc or name, precision=run.cfg.precision,
                   ray=run.cfg.ray or None)
    with run.locked():
        run.evaluations = run.stored_evaluations()
        run.evaluations[name] = {**settings, **result, "precision": run.cfg.precision}
        write_json(run.evaluations_path, run.evaluations)
    print(f"  {name}: {describe(result)}")
    return run.evaluations[name]


# =========================================================================== the protocol's tables


def rps_scores(table: rps_env.PolicyTable) -> dict:
    """Table 2's data for one RPS agent: exact win rate against each scripted test player, exact
    exploitability, and the agent's behaviour table."""
    return {"policy_table": table.to_json(),
            "winrate": {name: rps_env.win_rate(table, rps_env.scripted_table(player))
                        for name, player in rps_env.TEST_OPPONENTS.items()},
            "exploitability": rps_env.exploitability(table)}


def nearest_scripted(table: rps_env.PolicyTable) -> tuple[str, float]:
    """The scripted RPS player whose table is closest (mean total-variation distance over the 10
    observations)."""
    def rows(t):
        return np.vstack([t.turn1, t.turn2.reshape(9, 3)])
    distances = {name: 0.5 * np.abs(rows(table) - rows(rps_env.scripted_table(name))).sum(1).mean()
                 for name in rps_env.SCRIPTED_NAMES if name != "counter"}
    best = min(distances, key=distances.get)
    return best, float(distances[best])


def table4(evaluations: dict[str, dict[str, dict]], methods: dict[str, list[str]]) -> dict:
    """Table 4's data: per method, for each opponent the mean reward over its seeds and their
    standard deviation, the win rate pooled over seeds with its Wilson interval, and the min
    over opponents (mean and spread over seeds of each seed's worst reward).

    evaluations: {agent: {opponent: match result}}; methods: {method: [its agents (seeds)]}."""
    out = {}
    for method, agents in methods.items():
        runs = [evaluations[a] for a in agents]
        opponents = list(runs[0])
        rows = {}
        for o in opponents:
            rewards = np.array([r[o]["mean_reward"] for r in runs])
            wins, games = sum(r[o]["wins"] for r in runs), sum(r[o]["games"] for r in runs)
            rows[o] = dict(reward=float(rewards.mean()), reward_spread=float(rewards.std()), win_rate=wins / games,
                           win_ci=list(wilson(wins, games)), games=games, games_per_agent=runs[0][o]["games"],
                           seeds=len(runs))
        worst = [min(r[o]["mean_reward"] for o in opponents) for r in runs]
        rows["min"] = dict(reward=float(np.mean(worst)), reward_spread=float(np.std(worst)), seeds=len(runs))
        out[method] = rows
    return out


def budget_curve(run: Run, games: int) -> list[dict]:
    """Strength against FloBot as a function of PPO samples: the BC warm start (0 samples), then
    self-play seed 0 after each of its rounds (the run's ``curve`` members), ``games`` games each
    on the maps of seed + 2. Returns one dict per point: policy, samples (cumulative), result."""
    points, samples = [], 0
    for name in run.members("curve", "python csp.py --game generals"):
        samples += run.manifest["stages"][Path(name).stem].get("samples", 0) if name != "bc.pt" else 0
        result = cached(run, f"curve {Path(name).stem} vs FloBot", name, "flobot", games, run.cfg.seed + pipeline.CURVE_MAPS)
        points.append(dict(policy=Path(name).stem, samples=samples, **result))
    return points


# =========================================================================== zero-sum games and pools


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


# Whether a selector over a pool can gain anything: a pool whose members counter each other has no
# dominant member, a Nash mixture over several of them, and a best response to each opponent that
# beats the best single member. The thresholds a pool must meet before HASP is trained over it:
POOL_CRITERIA = dict(nash_weight=0.2, nash_members=2, gain_points=5.0, cycle_score=0.55)
NASH_SUPPORT = 0.01   # the Nash weight below which a member is out of the support (LP round-off, noise)


def pool_diversity(score: np.ndarray, names: list[str]) -> dict:
    """The diversity of a pool from its score matrix (n, n) (row against column, 1/2 on the diagonal):
    dominant: the members scoring >= 1/2 against every other;
    nash: the Nash mixture of the zero-sum game A = 2 score - 1 (solve_nash), and its support;
    effective_diversity: p^T [A]+ p with p the Nash mixture (Balduzzi et al. 2019): 0 when one member dominates;
    gain: what a selector told its opponent wins over the best single member, in score points, in the
    worst case over the pool's members as opponents (min_j max_i score_ij - max_i min_j score_ij: 0 when a
    member dominates) and on average over them (mean_j max_i score_ij - max_i mean_j score_ij);
    cycles: the 3-cycles a > b > c > a whose every edge scores >= POOL_CRITERIA's cycle_score;
    criteria: which of POOL_CRITERIA the pool meets."""
    score = np.asarray(score, dtype=np.float64)
    n = len(names)
    if score.shape != (n, n) or not np.allclose(score + score.T, 1.0):
        raise ValueError(f"a pool's score matrix must be ({n}, {n}) with score + score.T = 1, got shape {score.shape}")
    payoff = 2 * score - 1
    nash, _ = solve_nash(payoff)
    others = ~np.eye(n, dtype=bool)
    dominant = [names[i] for i in range(n) if (score[i][others[i]] >= 0.5).all()]
    worst_best = int(np.argmax(score.min(axis=1)))
    mean_best = int(np.argmax(score.mean(axis=1)))
    edge = score >= POOL_CRITERIA["cycle_score"]
    cycles = [[names[a], names[b], names[c]] for a in range(n) for b in range(n) for c in range(n)
              if a < b and a < c and b != c and edge[a, b] and edge[b, c] and edge[c, a]]
    out = dict(members=list(names), score=score.tolist(), dominant=dominant, nash=nash.tolist(),
               nash_support=[names[i] for i in range(n) if nash[i] >= NASH_SUPPORT],
               effective_diversity=float(nash @ np.clip(payoff, 0, None) @ nash),
               best_single=names[worst_best], gain=float(100 * (score.max(axis=0).min() - score[worst_best].min())),
               best_single_mean=names[mean_best],
               gain_mean=float(100 * (score.max(axis=0).mean() - score[mean_best].mean())), cycles=cycles)
    out["criteria"] = dict(
        no_dominant=not dominant,
        nash_spread=int((nash >= POOL_CRITERIA["nash_weight"]).sum()) >= POOL_CRITERIA["nash_members"],
        gain=out["gain"] >= POOL_CRITERIA["gain_points"], cycle=bool(cycles))
    return out


# =========================================================================== command line


def match_report(a: str, b: str, result: dict | None, asked: int | None = None) -> tuple[dict, str]:
    """match's JSON object and line for A's side. ``asked``: the match was interrupted after
    result["games"] of that many games (result None: before any had ended), and both say so."""
    keys = ("games", "wins", "draws", "losses", "score", "win_rate", "mean_reward")
    none = dict(games=0, wins=0, draws=0, losses=0, score=None, win_rate=None, mean_reward=None)   # no game ended
    out = dict(a=a, b=b, **({k: result[k] for k in keys} if result else none))
    text = f"{a} vs {b}: {describe(result) if result else 'no game had ended'}"
    if asked is not None:
        out.update(interrupted=True, games_asked=asked)
        text = f"interrupted after {out['games']} of {asked} games: {text}"
    return out, text


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="The paper's evaluation protocol on generals.io.")
    commands = parser.add_subparsers(dest="command", required=True)
    m = commands.add_parser("match", help="A against B, seats alternated, on seeded maps")
    m.add_argument("a", help=f"agent spec: {AGENT_SPECS}")
    m.add_argument("b", help="agent spec, as for A")
    m.add_argument("--gif", help="save game 0 as an animated GIF here")
    m.add_argument("--preset", help="map preset: 1v1 draws real 1v1 sizes and terrain (default: the paper's 12x12)")
    m.add_argument("--replays", help="save every game here as a .gioreplay file (the server's replay format)")
    m.add_argument("--ray", nargs="?", const=cluster.default_address(), metavar="ADDRESS",
                   help="play the shards of games as Ray tasks: alone, on a Ray of this machine's cores (or the "
                        "cluster in RAY_ADDRESS); with ADDRESS, on the cluster there. The same games and result")
    i = commands.add_parser("imitation", help="how often a checkpoint picks FloBot's action in FloBot's games")
    i.add_argument("checkpoint", help="a ConvPolicy checkpoint (.pt)")
    i.add_argument("--against", default="flobot", choices=IMITATION_OPPONENTS,
                   help="FloBot's opponent in the scored games: FloBot (both seats scored) or the random mover "
                        "(default: flobot)")
    c = commands.add_parser("curve", help="the FloBot budget curve of a run, into its results.json")
    c.add_argument("--run-dir", required=True, help="a generals run directory; its missing points are played and "
                   "stored in its evaluations.json and results.json (named explicitly: it may be a committed run)")
    for sub, games in ((m, 200), (i, 100), (c, 200)):
        sub.add_argument("--threads", type=int, default=1,
                         help="CPU threads of torch and the simulator's kernels (default: 1: more only spin on "
                              "these small networks, and slow every command beside them)")
        sub.add_argument("--games", type=int, default=games, help=f"games (default: {games})")
        sub.add_argument("--json", action="store_true", help="print one JSON object")
        sub.add_argument("--device", default="cpu", help="cpu or cuda (default: cpu)")
    for sub in (m, i):
        sub.add_argument("--precision", default="fp32", choices=["auto", *nets.PRECISIONS],
                         help="the networks' passes: fp32, bf16 autocast, or auto (bf16 where the device has "
                              "native bf16 units) (default: fp32)")
        sub.add_argument("--seed", type=int, default=0, help="seeds the maps and the agents (default: 0)")
        sub.add_argument("--max-ticks", type=int, default=400, help="tick cap; a game still running is a draw "
                                                                    "(default: 400)")
    args = parser.parse_args(argv)
    stop_on_sigterm()
    try:
        if args.threads < 1:
            raise ValueError(f"--threads must be at least 1, got {args.threads}")
        torch.set_num_threads(args.threads)
        generals_env.set_threads(args.threads)
        nets.check_device(args.device)
        if args.command != "curve" and args.max_ticks < 1:
            raise ValueError(f"--max-ticks must be at least 1, got {args.max_ticks}")
        precision = nets.resolve_precision(getattr(args, "precision", "fp32"), args.device)
        if args.command == "match":
            result = match(args.a, args.b, args.games, args.seed, args.max_ticks, device=args.device,
                           progress=not args.json or sys.stderr.isatty(), gif=args.gif, preset=args.preset, precision=precision,
                           replays=args.replays, ray=args.ray)
            out, text = match_report(args.a, args.b, result)
        elif args.command == "imitation":
            result = imitation(args.checkpoint, args.games, args.seed, args.max_ticks, args.device,
                               progress=not args.json or sys.stderr.isatty(), precision=precision, against=args.against)
            out = {k: result[k] for k in ("accuracy", "samples")}
            text = (f"{args.checkpoint}: FloBot's action {result['accuracy']:.1%} of {result['samples']} states, "
                    f"its moves {result['move_accuracy']:.1%} of {result['moves']}")
        else:
            given = {"run_dir": args.run_dir, "device": args.device, "threads": args.threads}
            run = Run.open(GeneralsConfig, "generals", given, existing=True)
            points = budget_curve(run, args.games)
            run.write_results("budget_curve", points)
            keys = ("policy", "samples", "games", "wins", "draws", "losses", "score")
            out = [{k: p[k] for k in keys} for p in points]
            text = "\n".join(f"{p['policy']:>20} ({p['samples']:>9,} samples): {describe(p)}" for p in points)
    except (FileNotFoundError, nets.CheckpointError, ValueError, cluster.RayError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as stop:
        if isinstance(stop, MatchInterrupted) and args.command == "match":  # the games that had ended, labelled
            out, text = match_report(args.a, args.b, stop.result, stop.games)
            print(json.dumps(out) if args.json else text)
        else:
            print("interrupted", file=sys.stderr)
        return 130
    print(json.dumps(out) if args.json else text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
