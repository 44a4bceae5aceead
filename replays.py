"""Replays of generals.io games: the server's replay files, read, played in the engine, and written.

``load_replay`` reads the server's .gior files (lz-string compressed, ``lz_decompress``) and its
.gioreplay JSON (versions 5-16) into a ``Replay``; ``play_replay`` plays one in the engine
(``generals_env.GeneralsEnv``), checking every recorded move against the rules, and
``describe_replay`` sums up its result; ``ReplayRecorder`` saves the engine's own games as
.gioreplay files that ``load_replay`` and ``play_replay`` read back (docs/generals_rules.md,
section 13).

`python replays.py FILE` plays a replay file and prints ``describe_replay``'s lines.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from typing import Callable

import numpy as np

from generals_env import (CAPTURE, CITY, DIRECTION_COL, DIRECTION_ROW, DOWN, GENERAL, LEFT, MAX_PLAYERS, MOUNTAIN,
                          NEUTRAL, PLAIN, RIGHT, TRADE, UP, GeneralsEnv, decode_action, encode_action)


# ----------------------------------------------------------------------------------------------
# Reading the server's replay files (.gior, .gioreplay)
# ----------------------------------------------------------------------------------------------

@dataclasses.dataclass
class Replay:
    """A real game: the start position and every executed move (replay versions 5-16)."""
    version: int
    id: str
    width: int
    height: int
    usernames: list
    cities: list
    city_armies: list
    generals: list
    mountains: list
    moves: list   # (player, start, end, is50, tick), in execution order
    afks: list    # (player, tick): surrender, leaving or AFK
    neutrals: list = dataclasses.field(default_factory=list)        # plain neutral tiles with an army
    neutral_armies: list = dataclasses.field(default_factory=list)  # parallel to neutrals
    modifiers: list = dataclasses.field(default_factory=list)       # modifier ids (none: the classic game)
    features: dict = dataclasses.field(default_factory=dict)        # non-classic tiles: {name: [tile, ...]}
    general_trades: list = dataclasses.field(default_factory=list)  # (player a, player b, tick), version 16+
    source: str = ""  # the file it was read from

    @property
    def name(self) -> str:
        return self.source or f"replay {self.id}"


# Modifier ids of the replay's modifiers slot (the server's MODIFIER_INDEXES)
MODIFIER_NAMES = ("Leapfrog", "CityState", "MistyVeil", "CrystalClear", "SilentWar", "Defenseless",
                  "Watchtower", "Torus", "CreepingFog")
# .gior slots of tiles that the classic game does not have (rules section 13.2)
FEATURE_SLOTS = {16: "swamps", 19: "lights", 22: "observatories", 23: "lookouts", 24: "deserts"}


# lz-string's output can grow with the square of its input (a few KB of back-references spell
# hundreds of millions of characters): real replays decompress to well under a million
MAX_REPLAY_CHARS = 8 * 2 ** 20


def lz_decompress(units, max_chars: int = MAX_REPLAY_CHARS) -> str:
    """lz-string's ``decompress`` over 16-bit code units (a sequence of ints): the inverse of
    ``compress``, which ``compressToUint8Array`` writes as big-endian byte pairs. Raises
    ValueError on data that is not a complete lz-string stream, or that would decompress to more
    than ``max_chars`` characters (its memory stays within a small multiple of that)."""
    units = list(units)
    total = 0
    length, reset, position, index = len(units), 32768, 32768, 1
    value = units[0] if units else 0

    def read(n_bits: int) -> int:
        nonlocal value, position, index
        bits = 0
        for power in range(n_bits):
            if value & position:
                bits |= 1 << power
            position >>= 1
            if position == 0:
                position = reset
                value = units[index] if index < length else 0
                index += 1
        return bits

    dictionary = {}
    first = read(2)
    if first == 2:
        return ""
    if first not in (0, 1):
        raise ValueError("not an lz-string stream")
    w = chr(read(8 if first == 0 else 16))
    dictionary[3], size, enlarge_in, n_bits, result = w, 4, 4, 3, [w]
    while True:
        if index > length:
            raise ValueError("lz-string stream ends early (truncated)")
        code = read(n_bits)
        if code in (0, 1):
            dictionary[size] = chr(read(8 if code == 0 else 16))
            code, size, enlarge_in = size, size + 1, enlarge_in - 1
        elif code == 2:
            return "".join(result)
        if enlarge_in == 0:
            enlarge_in, n_bits = 2 ** n_bits, n_bits + 1
        if code in dictionary:
            entry = dictionary[code]
        elif code == size:
            entry = w + w[0]
        else:
            raise ValueError("corrupt lz-string stream")
        result.append(entry)
        total += len(entry)
        if total > max_chars:
            raise ValueError(f"decompresses to more than {max_chars:,} characters, far beyond any real replay")
        dictionary[size], size, enlarge_in = w + entry[0], size + 1, enlarge_in - 1
        w = entry
        if enlarge_in == 0:
            enlarge_in, n_bits = 2 ** n_bits, n_bits + 1


def decode_gior(data: bytes) -> list:
    """A .gior file's bytes -> its JSON array (lz-string ``compressToUint8Array`` undone)."""
    if len(data) % 2:
        raise ValueError("odd number of bytes: not lz-string compressToUint8Array output (truncated?)")
    text = lz_decompress(data[i] << 8 | data[i + 1] for i in range(0, len(data), 2))
    # the code units are UTF-16: join surrogate pairs (a username's emoji) into one character
    slots = json.loads(text.encode("utf-16-le", "surrogatepass").decode("utf-16-le"))
    if not isinstance(slots, list) or len(slots) < 12:
        raise ValueError("not a replay array (expected at least 12 slots)")
    return slots


def load_replay(path, data: bytes | None = None) -> Replay:
    """Read a replay: .gior (the server's lz-string compressed array) or .gioreplay (JSON, with
    moves as objects or as arrays), from the file ``path`` or, given ``data``, from those bytes
    (``path`` then only names it and gives the format by its extension). Errors name the file
    and the problem."""
    path = str(path)
    try:
        if data is None:
            with open(path, "rb") as f:
                data = f.read()
        if path.endswith(".gior"):
            slots = decode_gior(data)
            keys = ("version", "id", "mapWidth", "mapHeight", "usernames", "stars", "cities", "cityArmies",
                    "generals", "mountains", "moves", "afks", "teams", "map_title", "neutrals", "neutralArmies")
            data = {key: slots[i] for i, key in enumerate(keys) if i < len(slots)}
            data["modifiers"] = slots[21] if len(slots) > 21 and slots[21] else []
            data["features"] = {name: slots[i] for i, name in FEATURE_SLOTS.items() if len(slots) > i and slots[i]}
            data["generalTrades"] = slots[27] if len(slots) > 27 and slots[27] else []
        else:
            data = json.loads(data.decode("utf-8"))
        for side in ("mapWidth", "mapHeight"):
            if not isinstance(data[side], int) or data[side] < 1:
                raise ValueError(f"{side} must be a positive whole number, got {data[side]!r}")
        moves = [(m["index"], m["start"], m["end"], int(m["is50"]), m["turn"])
                 if isinstance(m, dict) else tuple(int(x) for x in m[:5]) for m in data["moves"]]
        afks = [(a["index"], a["turn"]) if isinstance(a, dict) else (int(a[0]), int(a[1]))
                for a in data["afks"]]
        return Replay(int(data["version"]), data["id"], int(data["mapWidth"]),
                      int(data["mapHeight"]), list(data["usernames"]), list(data["cities"]),
                      list(data["cityArmies"]), list(data["generals"]), list(data["mountains"]),
                      moves, afks, list(data.get("neutrals") or []), list(data.get("neutralArmies") or []),
                      list(data.get("modifiers") or []), dict(data.get("features") or {}),
                      [tuple(int(x) for x in trade[:3]) for trade in data.get("generalTrades") or []], path)
    except OSError as error:
        raise ValueError(f"{path}: cannot be read ({error.strerror or error})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not text, so not a .gioreplay (JSON) replay; a .gior replay is read by its "
                         f"extension .gior") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not JSON ({error.msg} at line {error.lineno}), so not a .gioreplay replay (the "
                         f"server's replay as JSON; a .gior replay is read by its extension .gior)") from None
    except KeyError as error:
        kind = "the .gior replay array" if path.endswith(".gior") else "the .gioreplay JSON"
        raise ValueError(f"{path}: {kind} has no field {error.args[0]!r}") from None
    except (ValueError, TypeError, IndexError) as error:
        kind = ".gior (lz-string compressed) replay" if path.endswith(".gior") else ".gioreplay (JSON) replay"
        raise ValueError(f"{path}: not a readable {kind} ({error})") from None


# ----------------------------------------------------------------------------------------------
# Playing a replay in the engine
# ----------------------------------------------------------------------------------------------

def play_replay(replay: Replay, on_tick: Callable[[int, GeneralsEnv], None] | None = None,
                max_ticks: int | None = None) -> dict:
    """Replay a game in the engine, checking every recorded move against the rules.

    Each tick runs in the order of the server's replay core: the tick's AFK entries, then its
    moves, then growth, and only then the test whether the game is over. Versions 5-14 play
    under the classic move order, 15 and up under the move resolver (``rules="v15"``). The first AFK entry of
    a living player kills it without moving land (its later moves are not executed; in 1v1 the
    game ends after this tick, whose moves still count, so its general can still be captured);
    a second entry neutralises its land, its general becoming a city (rules section 9).

    Returns dict(final_tick, winner (-1 if none), kills [(killer, victim, tick)],
    land [tiles per player], army [army per player] (both after the last tick),
    quits [(player, tick)] (the AFK entries that applied), general_trades [(a, b, tick)] (rules
    6.3; the file records them from version 16), executed (moves carried out), not_executed [(player, start, end, tick, why)]
    with why one of "invalid" (not a legal move on the board it was checked on), "source lost"
    (a legal move at the start of the tick whose source tile an earlier move of the tick took),
    "source weakened" (the same, its source left with under 2 armies), "player gone" (its player
    had quit or lost), "never reached" (a second move of one player in one tick) and "after the
    end" (recorded past the game's end)). ``on_tick(tick, env)`` sees the board at the start
    (tick 0) and after each update, ``tick`` the turn counter it reached (the one-game GeneralsEnv
    is read-only to it).
    ``max_ticks``: play on, without moves, until the turn counter reaches it (a game the engine
    ended as a draw at its tick cap; files store no end).
    """
    if not 5 <= replay.version <= 16:
        raise ValueError(f"{replay.name}: version {replay.version} uses rules this "
                         f"simulator does not implement (it covers versions 5-16)")
    if replay.modifiers:
        names = [MODIFIER_NAMES[m] if 0 <= m < len(MODIFIER_NAMES) else f"modifier {m}" for m in replay.modifiers]
        raise ValueError(f"{replay.name}: plays with the modifiers {', '.join(names)}, which this "
                         f"simulator does not implement")
    if replay.features:
        raise ValueError(f"{replay.name}: its map has {', '.join(replay.features)}, which the classic "
                         f"game and this simulator do not have")
    if len(replay.usernames) > MAX_PLAYERS:
        raise ValueError(f"{replay.name}: {len(replay.usernames)} players; the simulator takes at most "
                         f"{MAX_PLAYERS}")
    H, W, P = replay.height, replay.width, len(replay.usernames)
    N = H * W
    kind = np.zeros(N, np.int8)
    owner = np.full(N, NEUTRAL, np.int8)
    army = np.zeros(N, np.int32)
    army[replay.neutrals] = replay.neutral_armies  # custom maps' neutral tiles that start with an army
    kind[replay.mountains] = MOUNTAIN
    kind[replay.cities], army[replay.cities] = CITY, replay.city_armies
    kind[replay.generals], owner[replay.generals] = GENERAL, np.arange(P)
    army[replay.generals] = 1
    env = GeneralsEnv(1, height=H, width=W, n_players=P, max_ticks=2 ** 30, autoreset=False,
                      city_regen=replay.version < 6, rules="classic" if replay.version <= 14 else "v15")
    shape = (1, H, W)
    env.set_state(kind.reshape(shape), owner.reshape(shape), army.reshape(shape), np.zeros(1, int))
    moves_by_tick = {}
    for player, start, end, half, tick in replay.moves:
        moves_by_tick.setdefault(tick, []).append((player, start, end, half))
    afks = sorted(replay.afks, key=lambda a: a[1])
    quit_count = [0] * P
    kills, trades, quits, not_executed, executed = [], [], [], [], 0
    last_tick = max([m[4] for m in replay.moves] + [a[1] for a in afks] + [0])
    if max_ticks is not None:
        last_tick = max(last_tick, max_ticks - 1)
    tick, next_afk = 0, 0

    def living():
        return [p for p in range(P) if quit_count[p] == 0 and env.generals[0, p] >= 0]

    if on_tick is not None:
        on_tick(0, env)

    while tick <= last_tick:
        while next_afk < len(afks) and afks[next_afk][1] <= tick:
            q = afks[next_afk][0]
            quit_count[q] += 1
            quits.append((int(q), int(afks[next_afk][1])))
            if quit_count[q] == 2 and env.generals[0, q] >= 0:   # neutralise
                mine = env._owner[0] == q
                env._owner[0, mine] = NEUTRAL
                env._kind[0, env.generals[0, q]] = CITY
                env._general[0, q] = -1
            next_afk += 1
        alive = set(living())
        actions = np.full((1, P), env.pass_action, dtype=np.int64)
        tried = {}
        for player, start, end, half in moves_by_tick.get(tick, []):
            direction = {-W: UP, 1: RIGHT, W: DOWN, -1: LEFT}.get(end - start)
            if player not in alive:
                not_executed.append((player, start, end, tick, "player gone"))
            elif player in tried:
                not_executed.append((player, start, end, tick, "never reached"))
            elif direction is None or (direction in (RIGHT, LEFT) and start // W != end // W):
                not_executed.append((player, start, end, tick, "invalid"))
            else:
                actions[0, player] = encode_action(start // W, start % W, direction, half, W)
                tried[player] = (start, end, bool(env._owner[0, start] == player and env._army[0, start] >= 2
                                                  and env._kind[0, end] != MOUNTAIN))
        _, _, _, _, info = env.step(actions)
        for player, (start, end, valid_at_start) in tried.items():
            if not info["illegal"][0, player]:
                executed += 1
            elif not valid_at_start:
                not_executed.append((player, start, end, tick, "invalid"))
            else:
                lost = env._owner[0, start] != player
                not_executed.append((player, start, end, tick, "source lost" if lost else "source weakened"))
        for what, a, b in info["events"][0]:
            if what >= 0:
                (kills if what == CAPTURE else trades).append((int(a), int(b), tick))
        tick += 1
        if on_tick is not None:
            on_tick(tick, env)
        if len(living()) <= 1:
            break
    not_executed += [(player, start, end, t, "after the end") for t in sorted(moves_by_tick) if t >= tick
                     for player, start, end, _ in moves_by_tick[t]]
    alive = living()
    return dict(final_tick=tick, winner=alive[0] if len(alive) == 1 else -1, kills=kills,
                land=[int((env._owner[0] == p).sum()) for p in range(P)],
                army=[int(env._army[0][env._owner[0] == p].sum()) for p in range(P)],
                quits=quits, general_trades=trades, executed=executed, not_executed=not_executed)


def describe_replay(replay: Replay, result: dict) -> str:
    """play_replay's result in a few lines: who played, the final tick, the winner, kills, trades, land and army."""
    names = replay.usernames
    name = lambda p: f"{names[p]} (player {p})" if 0 <= p < len(names) else f"player {p}"  # noqa: E731
    lines = [f"{replay.name}: version {replay.version}, {replay.width}x{replay.height}, "
             f"{len(names)} players: {', '.join(names)}",
             f"final tick {result['final_tick']}, winner: {name(result['winner']) if result['winner'] >= 0 else 'none'}"]
    events = ([(tick, f"{name(killer)} captured the general of {name(victim)}")
               for killer, victim, tick in result["kills"]]
              + [(tick, f"{name(a)} and {name(b)} traded generals") for a, b, tick in result["general_trades"]]
              + [(tick, f"{name(p)} left the game") for p, tick in result["quits"]])
    lines += [f"tick {tick}: {text}" for tick, text in sorted(events, key=lambda event: event[0])]
    lines += [f"{name(p)}: land {land}, army {army}" for p, (land, army) in enumerate(zip(result["land"],
                                                                                             result["army"]))]
    lines.append(f"moves executed {result['executed']}, not executed {len(result['not_executed'])}")
    if result["general_trades"] != [tuple(trade) for trade in replay.general_trades]:
        lines.append(f"the file records the general trades {replay.general_trades}, the simulation "
                     f"{result['general_trades']}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# Recording the engine's games as replays
# ----------------------------------------------------------------------------------------------

REPLAY_VERSION = {"classic": 7, "v15": 16}  # the server version whose move order each rule set plays


class ReplayRecorder:
    """The games of a GeneralsEnv built with autoreset=False, as the server's replays: a .gioreplay
    JSON object each (rules section 13.1; version 7 under the classic order, 16 under the move
    resolver, with its general trades), which ``load_replay`` and ``play_replay`` read back.

    Call ``before(env)`` before the first step and ``after(env, actions, info, active)`` after each
    (``active``: the games still running before the step); ``replay(e, usernames, replay_id)``
    then gives game e. Only executed moves are kept, each stamped with the tick whose update
    carried it out, in the order the tick's players moved."""

    def __init__(self):
        self.start = None

    def before(self, env: GeneralsEnv) -> None:
        if env.autoreset:
            raise ValueError("ReplayRecorder records games of a GeneralsEnv built with autoreset=False")
        if self.start is None:
            self.env = env
            self.start = dict(kind=env._kind.copy(), army=env._army.copy(), generals=env._general.copy())
            self.moves = [[] for _ in range(env.n_envs)]
            self.trades = [[] for _ in range(env.n_envs)]

    def after(self, env: GeneralsEnv, actions: np.ndarray, info: dict, active: np.ndarray) -> None:
        moved = active[:, None] & (actions != env.pass_action) & (info["illegal"] == 0)
        P = env.n_players
        for e in np.flatnonzero(moved.any(axis=1)):
            tick = int(env.tick[e]) - 1  # an ended game keeps its final tick: the same one
            for k in range(P):
                p = k if tick % 2 == 0 else P - 1 - k
                if moved[e, p]:
                    row, col, direction, half = decode_action(int(actions[e, p]), env.height, env.width)
                    start = row * env.width + col
                    end = start + int(DIRECTION_ROW[direction]) * env.width + int(DIRECTION_COL[direction])
                    self.moves[e].append(dict(index=p, start=start, end=end, is50=bool(half), turn=tick))
            for what, a, b in info["events"][e]:
                if what == TRADE:
                    self.trades[e].append([int(a), int(b), tick])

    def replay(self, e: int, usernames, replay_id: str) -> dict:
        env, kind, army = self.env, self.start["kind"][e], self.start["army"][e]
        if len(usernames) != env.n_players:
            raise ValueError(f"{len(usernames)} usernames for {env.n_players} players")
        cities = np.flatnonzero(kind == CITY)
        neutrals = np.flatnonzero((kind == PLAIN) & (army > 0))
        return dict(version=REPLAY_VERSION[env.rules], id=replay_id, mapWidth=env.width, mapHeight=env.height,
                    usernames=list(usernames), stars=[0] * env.n_players, cities=cities.tolist(),
                    cityArmies=army[cities].tolist(), generals=self.start["generals"][e].tolist(),
                    mountains=np.flatnonzero(kind == MOUNTAIN).tolist(), moves=self.moves[e], afks=[], teams=None,
                    map_title=None, neutrals=neutrals.tolist(), neutralArmies=army[neutrals].tolist(),
                    generalTrades=self.trades[e])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Play a replay file (.gior or .gioreplay) in the engine and print "
                                                 "its result.")
    parser.add_argument("file", help="the replay file")
    args = parser.parse_args(argv)
    try:
        replay = load_replay(args.file)
        print(describe_replay(replay, play_replay(replay)), flush=True)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # the reader of a pipe (| head) stopped early: what it read is whole
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


if __name__ == "__main__":
    sys.exit(main())
