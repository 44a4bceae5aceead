"""generals.io's bot API: a bot client that plays any agent of evaluate.py, a local server that
speaks the same protocol over the project's engine and shows a page (``generals.html``) to watch
replays and play against an agent in the browser, and a terminal game against an agent.

    python bot.py online AGENT (--game-id ID | --queue 1v1) [--server URL] [--games N]
    python bot.py serve [--port 5000] [--tick-seconds 0.5] [--seed S]     # then open http://127.0.0.1:5000/
    python bot.py play AGENT [--seat 0] [--seed S] [--max-ticks T]

AGENT is any agent spec of ``evaluate.py`` (``flobot``, ``random``, a checkpoint, a HASP
checkpoint, ``greedy:PATH``). The bot's user id is a secret: give it in ``GENERALS_USER_ID`` (or
``--user-id``), never in a committed file; ``GENERALS_SERVER`` and ``GENERALS_GAME_ID`` set the
server and the custom game. The protocol is section 15 of the rules specification: the client
joins, patches each ``game_update``'s ``map_diff`` and ``cities_diff`` into the bot-API arrays
(section 12), rebuilds the player's view as a one-game ``GeneralsEnv`` (``ViewEnv``) so that every
agent reads the planes it was trained on, and answers each tick with at most one ``attack``.

``LocalServer`` runs games of ``GeneralsEnv`` on the loopback address: custom rooms
(``join_private`` + ``set_force_start``) and a 1v1 queue, one tick every ``tick_seconds``, each
player's queued moves popped until one is valid (rules section 4.4), and a game still running at
``max_ticks`` ended as a draw (``game_lost`` with ``draw: true``, an addition of this server).
Two more additions serve the page: ``POST /replay`` plays a replay file in the engine and returns
every tick's board (``replay_timeline``), and the event ``add_agent(room, spec)`` brings an agent
into a room as one more bot-API client.
"""
from __future__ import annotations

import argparse
import asyncio
import os
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

import evaluate
import generals_env
import nets
import pipeline
import render
import replays
from maps import make_map_spec

DEFAULT_SERVER = "https://botws.generals.io"


class ProtocolError(RuntimeError):
    """A message from the server that does not follow the bot API."""


# =========================================================================== the bot-API arrays


def patch(old: list, diff) -> list:
    """The array after applying ``diff`` to ``old`` (rules section 12.3): alternating keep counts
    and changed segments ``[keep, n_changed, values..., keep, ...]``. Raises ProtocolError on a
    diff that is not a flat list of numbers or that reads past either list."""
    if not isinstance(diff, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in diff):
        raise ProtocolError(f"a diff must be a flat list of numbers, got {type(diff).__name__} {str(diff)[:60]}")
    out, i = [], 0
    while i < len(diff):
        keep = diff[i]
        if keep != int(keep) or keep < 0 or len(out) + keep > len(old):
            raise ProtocolError(f"diff keeps {keep} entries at position {len(out)} of an array of {len(old)}")
        out.extend(old[len(out):len(out) + int(keep)])
        i += 1
        if i < len(diff):
            changed = diff[i]
            if changed != int(changed) or changed < 0 or i + 1 + changed > len(diff):
                raise ProtocolError(f"diff changes {changed} entries at position {len(out)} but carries "
                                    f"{len(diff) - i - 1} values")
            out.extend(diff[i + 1:i + 1 + int(changed)])
            i += 1 + int(changed)
    return out


def make_diff(old: list, new: list) -> list:
    """The shortest segments that ``patch`` turns from ``old`` into ``new`` (what a server sends)."""
    diff, i, n = [], 0, len(new)
    while i < n:
        start = i
        while i < n and i < len(old) and old[i] == new[i]:
            i += 1
        diff.append(i - start)
        if i >= n:
            break
        start = i
        while i < n and not (i < len(old) and old[i] == new[i]):
            i += 1
        diff += [i - start, *new[start:i]]
    return diff


def encode_map(view: dict) -> list:
    """The bot-API map array ``[W, H, armies..., terrain...]`` of an ``api_view`` dict."""
    return [view["width"], view["height"], *view["armies"], *view["terrain"]]


class ClientGame:
    """One game as the client sees it: the patched map and cities of every update so far.

    ``update(data)`` takes a ``game_update`` payload and returns the view in the keys of
    ``GeneralsEnv.api_view`` (turn, width, height, armies, terrain, cities, generals, scores),
    or raises ProtocolError naming what is wrong with it."""

    TERRAIN_NAMES = {-5: "lookout", -6: "observatory"}

    def __init__(self, player: int, n_players: int):
        self.player, self.n_players = player, n_players
        self.map, self.cities, self.turn = [], [], -1

    def update(self, data) -> dict:
        if not isinstance(data, dict):
            raise ProtocolError(f"game_update must be an object, got {type(data).__name__}")
        missing = [k for k in ("turn", "map_diff", "cities_diff", "generals", "scores") if k not in data]
        if missing:
            raise ProtocolError(f"game_update lacks {', '.join(missing)}")
        turn = data["turn"]
        if not isinstance(turn, int) or turn <= self.turn:
            raise ProtocolError(f"game_update turn {turn!r} after turn {self.turn}")
        where = f"game_update at turn {turn}"
        try:
            new_map, new_cities = patch(self.map, data["map_diff"]), patch(self.cities, data["cities_diff"])
        except ProtocolError as e:
            raise ProtocolError(f"{where}: {e}") from None
        if len(new_map) < 2 or any(not isinstance(v, int) for v in new_map[:2]):
            raise ProtocolError(f"{where}: the map does not start with its width and height")
        width, height = new_map[0], new_map[1]
        n = width * height
        if width < 2 or height < 2 or len(new_map) != 2 + 2 * n:
            raise ProtocolError(f"{where}: a {width}x{height} map needs {2 + 2 * n} entries, got {len(new_map)}")
        armies, terrain = new_map[2:2 + n], new_map[2 + n:]
        special = sorted({self.TERRAIN_NAMES[t] for t in terrain if t in self.TERRAIN_NAMES})
        if special:
            raise ProtocolError(f"{where}: modern special tiles ({', '.join(special)}) are not in the classic game")
        if any(not isinstance(t, int) or not -4 <= t < self.n_players for t in terrain):
            raise ProtocolError(f"{where}: terrain codes must be -4..{self.n_players - 1}")
        if any(not isinstance(a, int) or a < 0 for a in armies):
            raise ProtocolError(f"{where}: armies must be non-negative integers")
        if any(not isinstance(c, int) or not 0 <= c < n for c in new_cities):
            raise ProtocolError(f"{where}: a city index is off the {width}x{height} map")
        generals = data["generals"]
        if (not isinstance(generals, list) or len(generals) != self.n_players
                or any(not isinstance(g, int) or not -1 <= g < n for g in generals)):
            raise ProtocolError(f"{where}: generals must list one tile or -1 for each of {self.n_players} players")
        scores = data["scores"]
        if (not isinstance(scores, list) or not all(isinstance(s, dict) and all(isinstance(s.get(k), int) for k in
                                                                                 ("total", "tiles", "i"))
                                                    for s in scores)
                or sorted(s["i"] for s in scores) != list(range(self.n_players))):
            raise ProtocolError(f"{where}: scores must hold one {{total, tiles, i, dead}} per player")
        self.map, self.cities, self.turn = new_map, new_cities, turn
        return dict(turn=turn, width=width, height=height, armies=armies, terrain=terrain, cities=new_cities,
                    generals=list(generals), scores=sorted(scores, key=lambda s: s["i"]))


class ViewEnv(generals_env.GeneralsEnv):
    """One player's game rebuilt from its bot-API views, so that every agent plays it as a
    one-game ``GeneralsEnv``: visible tiles as they are, fog as empty land, fog obstacles as
    mountains, the public scores in the score planes and, with ``memory``, the memory planes
    kept from the views as the engine keeps them.

    ``load(view, executed)`` -> (obs (1, n_players, C, H, W), info with "action_mask"); only the
    player's own row is meaningful. ``executed``: the action index of the player's move that the
    server carried out since the last view (None: none). The planes equal the engine's for the
    same history (a test checks it tile by tile); the action mask differs in one way: a fogged
    obstacle cannot be moved into, since the player cannot tell a city from a mountain there.
    """

    def __init__(self, height: int, width: int, n_players: int, player: int, memory: bool):
        super().__init__(1, height=height, width=width, n_players=n_players, autoreset=False, memory=memory)
        if not 0 <= player < n_players:
            raise ValueError(f"player {player} out of range [0, {n_players})")
        self.player = player

    def load(self, view: dict, executed: int | None = None):
        if (view["height"], view["width"]) != (self.height, self.width):
            raise ProtocolError(f"the map changed size to {view['width']}x{view['height']} during the game")
        terrain, armies = np.asarray(view["terrain"]), np.asarray(view["armies"])
        kind = np.where((terrain == -2) | (terrain == -4), generals_env.MOUNTAIN, generals_env.PLAIN)
        kind[np.asarray(view["cities"], dtype=np.int64)] = generals_env.CITY
        owner = np.where(terrain >= 0, terrain, generals_env.NEUTRAL)
        general = np.full(self.n_players, -1, dtype=np.int64)
        for q, tile in enumerate(view["generals"]):
            if tile >= 0:
                if owner[tile] != q:
                    raise ProtocolError(f"turn {view['turn']}: player {q}'s general on tile {tile} is not its own")
                kind[tile], general[q] = generals_env.GENERAL, tile
        self._kind[0], self._owner[0] = kind, owner
        self._army[0] = np.where(terrain >= -1, armies, 0)
        self._general[0], self.tick[0] = general, view["turn"]
        self._active[0], self._needs_reset = True, False
        if self.memory and executed is not None:
            actions = np.full((1, self.n_players), self.pass_action, dtype=np.int64)
            actions[0, self.player] = executed
            self._remember_moves(actions, np.zeros((1, self.n_players), dtype=np.int32))
        obs, info = self._observe(empty_info=True)
        totals = np.array([[s["total"], s["tiles"]] for s in view["scores"]], dtype=np.int64)
        mine = totals[self.player]
        others = totals.sum(axis=0) - mine
        cap = np.iinfo(generals_env.OBS_DTYPE).max
        for plane, value in zip(("own_total_army", "enemy_total_army", "own_land", "enemy_land"),
                                (mine[0], others[0], mine[1], others[1])):
            obs[0, self.player, generals_env.OBS_PLANES.index(plane)] = min(int(value), cap)
        return obs, info


def classic_game_start(start) -> tuple[int, int]:
    """(player index, number of players) of a ``game_start`` payload, or ProtocolError if it is not
    a classic game (modern servers announce swamps, lights and modifiers there)."""
    if not isinstance(start, dict) or not isinstance(start.get("playerIndex"), int) \
            or not isinstance(start.get("usernames"), list):
        raise ProtocolError("game_start must carry playerIndex and usernames")
    player, n_players = start["playerIndex"], len(start["usernames"])
    if not 2 <= n_players <= generals_env.MAX_PLAYERS or not 0 <= player < n_players:
        raise ProtocolError(f"game_start: player {player} of {n_players} players")
    options = start.get("options") if isinstance(start.get("options"), dict) else {}
    modern = [name for name in ("swamps", "lights") if start.get(name)]
    modern += [f"modifiers {options['modifiers']}"] if options.get("modifiers") else []
    if modern:
        raise ProtocolError(f"game_start announces {', '.join(map(str, modern))}: this client plays the classic game")
    return player, n_players


def move_of(action: int, height: int, width: int) -> tuple[int, int, bool] | None:
    """(start tile, end tile, is50) of an engine action index, or None for the pass."""
    move = generals_env.decode_action(action, height, width)
    if move is None:
        return None
    row, col, direction, half = move
    end = (row + generals_env.DIRECTION_ROW[direction]) * width + col + generals_env.DIRECTION_COL[direction]
    return row * width + col, int(end), half


# =========================================================================== the client


def tick_and_turn(tick: int) -> str:
    """A tick count as the page and generals.io show it: the bot API's ``turn`` counts ticks
    (half-turns), and the "Turn" the game shows is the tick count halved (docs/generals_rules.md)."""
    return f"tick {tick} (turn {tick // 2})"


MAX_REPLAY_BYTES = 8 * 2 ** 20  # the largest replay file POST /replay accepts (real ones are under 1 MB)


@dataclass
class BotConfig:
    agent: str
    server: str = field(default_factory=lambda: os.environ.get("GENERALS_SERVER", DEFAULT_SERVER))
    user_id: str = field(default_factory=lambda: os.environ.get("GENERALS_USER_ID", ""))
    game_id: str = field(default_factory=lambda: os.environ.get("GENERALS_GAME_ID", ""))
    queue: str = "private"         # private (the custom game game_id) or 1v1
    username: str = ""             # set once per account with set_username (bot names start with "[Bot] ")
    games: int = 1
    max_game_seconds: float = 3600.0   # give up a game (and leave it) after this long
    start_seconds: float = 600.0       # give up waiting for a game to start after this long
    connect_attempts: int = 3
    device: str = "cpu"
    precision: str = "fp32"
    seed: int = 0

    def check(self) -> None:
        if not self.user_id:
            raise ValueError("no bot user id: set GENERALS_USER_ID or pass --user-id")
        if self.queue not in ("private", "1v1"):
            raise ValueError(f"unknown queue {self.queue!r}: choose private or 1v1")
        if self.queue == "private" and not self.game_id:
            raise ValueError("a private game needs its id: set GENERALS_GAME_ID or pass --game-id")
        if self.games < 1 or self.connect_attempts < 1:
            raise ValueError("--games and --connect-attempts must be at least 1")


class BotClient:
    """Plays ``cfg.games`` games of ``cfg.agent`` on a bot-API server. ``run()`` returns one dict per
    game (result: won, lost or draw; turns; killer); ``player`` and ``views`` are the seat and the
    views (turn -> api_view dict) of the last game, for checks. Every wait is bounded: connecting (``connect_attempts``
    with a back-off), the start of a game and the game itself; on any error the client leaves the
    game, disconnects and raises it (ProtocolError, ConnectionError or TimeoutError)."""

    SERVER_ERRORS = ("gio_error", "error_user_id", "error_banned", "server_down", "server_restart")

    def __init__(self, cfg: BotConfig, log: Callable[[str], None] = print):
        cfg.check()
        self.cfg, self.log = cfg, log
        self.make_agent = evaluate.agent_factory(cfg.agent, cfg.device, cfg.seed, cfg.precision)
        self.views: dict[int, dict] = {}
        self.player = None   # the seat of the last game
        self.sio = self.events = None

    def _queue_event(self, name):
        async def handler(*args):
            await self.events.put((name, args))
        return handler

    async def _connect(self) -> None:
        import socketio
        for attempt in range(self.cfg.connect_attempts):
            try:
                await self.sio.connect(self.cfg.server, transports=["websocket"], wait_timeout=10)
                return
            except socketio.exceptions.ConnectionError as e:
                if attempt + 1 == self.cfg.connect_attempts:
                    raise ConnectionError(f"could not connect to {self.cfg.server} "
                                          f"({self.cfg.connect_attempts} attempts): {e}") from None
                await asyncio.sleep(10.0 * 2 ** attempt)  # the server bans clients that reconnect too often

    async def _next(self, deadline: float, waiting_for: str):
        remaining = deadline - time.monotonic()
        try:
            name, args = await asyncio.wait_for(self.events.get(), timeout=max(remaining, 0.0))
        except asyncio.TimeoutError:
            raise TimeoutError(f"no {waiting_for} from {self.cfg.server} in time") from None
        if name == "disconnect":
            raise ConnectionError(f"lost the connection to {self.cfg.server} while waiting for {waiting_for}")
        if name in self.SERVER_ERRORS:
            raise ConnectionError(f"{self.cfg.server} sent {name}: {args[0] if args else ''}")
        return name, args

    async def run(self) -> list[dict]:
        import aiohttp
        import socketio  # imported here: importing bot.py needs neither
        session = aiohttp.ClientSession()   # ours, so that it is closed however the games end
        self.sio = socketio.AsyncClient(reconnection=False, http_session=session, handle_sigint=False)
        self.events = asyncio.Queue()
        for name in ("game_start", "game_update", "game_won", "game_lost", "error_set_username", "disconnect",
                     *self.SERVER_ERRORS):
            self.sio.on(name, self._queue_event(name))
        results = []
        try:
            await self._connect()
            if self.cfg.username:
                await self.sio.emit("set_username", (self.cfg.user_id, self.cfg.username))
            for g in range(self.cfg.games):
                results.append(await self._play_one())
                self.log(f"game {g + 1}/{self.cfg.games}: {results[-1]['result']} at "
                         f"{tick_and_turn(results[-1]['turns'])}")
                await self.sio.emit("leave_game")
        except BaseException:
            if self.sio.connected:
                await self.sio.emit("leave_game")
            raise
        finally:
            if self.sio.connected:
                await self.sio.disconnect()
            await session.close()
        return results

    async def _play_one(self) -> dict:
        cfg = self.cfg
        if cfg.queue == "private":
            await self.sio.emit("join_private", (cfg.game_id, cfg.user_id))
            await self.sio.emit("set_force_start", (cfg.game_id, True))
        else:
            await self.sio.emit("join_1v1", cfg.user_id)
        deadline = time.monotonic() + cfg.start_seconds
        while True:
            name, args = await self._next(deadline, "game_start")
            if name == "game_start":
                break
            if name == "error_set_username" and args and args[0]:
                self.log(f"set_username refused: {args[0]}")
        start = args[0]
        player, n_players = classic_game_start(start)
        self.player = player
        game, self.views = ClientGame(player, n_players), {}
        env = agent = None
        sent, handled, executed, index = None, -1, None, 0
        deadline = time.monotonic() + cfg.max_game_seconds
        while True:
            name, args = await self._next(deadline, "the next game_update")
            if name == "game_won":
                return dict(result="won", turns=game.turn, killer=None)
            if name == "game_lost":
                info = args[0] if args and isinstance(args[0], dict) else {}
                return dict(result="draw" if info.get("draw") else "lost", turns=game.turn, killer=info.get("killer"))
            if name != "game_update":
                continue
            view = game.update(args[0])
            self.views[view["turn"]] = view
            if env is None:
                env = ViewEnv(view["height"], view["width"], n_players, player,
                              memory=evaluate.needs_memory(self.make_agent.channels))
                agent = self.make_agent(1, player)
            handled = args[0].get("attackIndex", handled)
            if sent is not None and isinstance(handled, int) and handled >= sent[0]:
                executed, sent = sent[1], None  # the server took our last move off its queue
            obs, info = env.load(view, executed)
            executed = None
            action = int(agent.act(env, obs, info["action_mask"])[0, 0])
            move = move_of(action, env.height, env.width)
            if move is not None:
                if sent is not None:  # the last move was not carried out yet: do not let moves pile up
                    await self.sio.emit("clear_moves")
                index += 1
                await self.sio.emit("attack", (*move, index))
                sent = (index, action)


# =========================================================================== the local server

PAGE = Path(__file__).resolve().parent / "generals.html"   # the browser page the local server shows at /


def replay_timeline(name: str, data: bytes) -> dict:
    """What the page's replay viewer shows of a replay (``data``, the bytes of file ``name``, .gior
    or .gioreplay), played in the engine: the board at tick 0 (kind, owner, army (H*W,) lists) and,
    for each later tick, the tiles the update changed as a flat list [tile, kind, owner, army, ...];
    plus who played and play_replay's result. Raises ValueError naming what is wrong."""
    replay = replays.load_replay(name, data)
    start, latest, diffs = {}, {}, []   # the board at tick 0, the board now, each tick's changes

    def on_tick(tick, env):
        board = np.stack([env.kind[0].ravel(), env.owner[0].ravel(), env.army[0].ravel()]).astype(np.int64)
        if latest:
            changed = np.flatnonzero((board != latest["board"]).any(axis=0))
            diffs.append(np.column_stack([changed, board[:, changed].T]).ravel().tolist())
        else:
            start.update(zip(("kind", "owner", "army"), board.tolist()))
        latest["board"] = board
    result = replays.play_replay(replay, on_tick=on_tick)
    return dict(name=Path(name).name, version=replay.version, width=replay.width, height=replay.height,
                usernames=replay.usernames, **start, diffs=diffs,
                result=dict(final_tick=result["final_tick"], winner=result["winner"], kills=result["kills"],
                            general_trades=result["general_trades"], quits=result["quits"], land=result["land"],
                            army=result["army"], executed=result["executed"],
                            not_executed=len(result["not_executed"])))


@dataclass
class _Player:
    sid: str
    name: str
    queue: deque = field(default_factory=deque)  # (start, end, is50, attack index)
    sent: int = 0      # the attack index of the latest queued move (the client's, or a count)
    handled: int = 0   # the attack index of the latest move taken off the queue (game_update's attackIndex)
    alive: bool = True
    last_map: list = field(default_factory=list)
    last_cities: list = field(default_factory=list)


class LocalServer:
    """A generals.io bot-API server on ``host`` running the project's engine, for tests and for
    watching agents play through the real protocol. Use as a context manager; ``url`` is where
    it listens (``port=0``: a free port). ``views[(game_id, player)]`` records every view sent
    (turn -> api_view dict) when ``record``; ``results`` lists each finished game's winner and turns.
    ``tamper(game_id, player, payload)`` may return a changed ``game_update`` payload (tests).
    ``log``: called with one line per join, game start and result (None: silent)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, tick_seconds: float = 0.5, max_ticks: int = 2000,
                 seed: int = 0, preset: str | None = None, rules: str = "classic", record: bool = False,
                 tamper: Callable[[str, int, dict], dict] | None = None, log: Callable[[str], None] | None = None):
        if tick_seconds < 0 or max_ticks < 1:
            raise ValueError("tick_seconds must be >= 0 and max_ticks >= 1")
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port must be 0-65535 (0: any free port), got {port}")
        self.log = log or (lambda line: None)
        self.host, self.port, self.tick_seconds, self.max_ticks = host, port, tick_seconds, max_ticks
        self.seed, self.preset, self.rules, self.record, self.tamper = seed, preset, rules, record, tamper
        self.views: dict[tuple[str, int], dict[int, dict]] = {}
        self.results: list[dict] = []
        self.rooms: dict[str, dict] = {}      # game id -> {players: {sid: _Player}, force: set, running: bool}
        self.sid_room: dict[str, str] = {}
        self.queue_1v1: list[tuple[str, str]] = []
        self.games_started = 0
        self._thread = self._loop = self._runner = self._error = None
        self._ready = threading.Event()

    # -- lifecycle ------------------------------------------------------------------------------
    def __enter__(self) -> "LocalServer":
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()
        if not self._ready.wait(30):
            raise RuntimeError("the local server did not start within 30 s")
        if isinstance(self._error, OSError):  # the address is taken, or not this machine's
            raise ConnectionError(f"cannot serve on {self.host}:{self.port}: "
                                  f"{self._error.strerror or self._error}") from None
        if self._error is not None:
            raise self._error
        return self

    def __exit__(self, *exc) -> None:
        if self._loop is not None:
            asyncio.run_coroutine_threadsafe(self._shutdown(), self._loop).result(10)
            self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def _serve(self) -> None:
        self._loop = asyncio.new_event_loop()
        try:
            self._loop.run_until_complete(self._start())
        except Exception as e:  # reported to __enter__
            self._error = e
            self._ready.set()
            return
        self._ready.set()
        self._loop.run_forever()

    async def _start(self) -> None:
        import socketio
        from aiohttp import web
        self.sio = socketio.AsyncServer(async_mode="aiohttp", cors_allowed_origins="*")
        app = web.Application(client_max_size=MAX_REPLAY_BYTES)   # replays sent to /replay
        app.router.add_get("/", self._page)
        app.router.add_post("/replay", self._replay)
        self.sio.attach(app)
        handlers = {"set_username": self._set_username, "join_private": self._join_private,
                    "set_force_start": self._set_force_start, "join_1v1": self._join_1v1, "attack": self._attack,
                    "clear_moves": self._clear_moves, "surrender": self._quit, "leave_game": self._quit,
                    "disconnect": self._disconnect, "add_agent": self._add_agent}
        for name, handler in handlers.items():
            self.sio.on(name, handler)
        self._runner = web.AppRunner(app, shutdown_timeout=2.0)   # open pages and bots do not hold a stop up
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        await site.start()
        self.port = self._runner.addresses[0][1]

    async def _shutdown(self) -> None:
        for room in list(self.rooms.values()):   # a disconnect may drop an emptied room meanwhile
            for sid in list(room["players"]):
                await self.sio.disconnect(sid)
        await self._runner.cleanup()
        others = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]  # games, pings
        for task in others:
            task.cancel()
        await asyncio.gather(*others, return_exceptions=True)

    # -- the browser page ---------------------------------------------------------------------
    async def _page(self, request):
        from aiohttp import web
        return web.FileResponse(PAGE)

    async def _replay(self, request):
        """POST a replay file's bytes (?name=FILE, whose extension gives the format): its timeline as JSON."""
        from aiohttp import web
        name = request.query.get("name", "replay.gioreplay")
        try:
            data = await request.read()
        except web.HTTPRequestEntityTooLarge:
            return web.json_response(dict(error=f"{name}: larger than {MAX_REPLAY_BYTES // 2 ** 20} MB, far beyond "
                                                f"any real replay"), status=413)
        try:
            timeline = await asyncio.get_running_loop().run_in_executor(None, replay_timeline, name, data)
        except ValueError as error:
            return web.json_response(dict(error=str(error)), status=400)
        return web.json_response(timeline)

    async def _add_agent(self, sid, game_id=None, spec=None, *rest):
        """An addition of this server: an agent (any evaluate.py spec) joins room ``game_id`` as one
        more bot-API client and force-starts, so that a person in the page can play against it."""
        room = self.rooms.get(game_id) if isinstance(game_id, str) else None
        if room is None or room["running"] or not isinstance(spec, str) or not spec:
            await self.sio.emit("gio_error", "add_agent needs (the id of a room you are in, before it starts, "
                                             "an agent spec)", to=sid)
            return
        if spec.startswith(evaluate.PYTHON_PREFIX):   # code from a path runs only when its owner names it
            await self.sio.emit("gio_error", f"agent {spec}: a py: agent runs code from a file, so it is never taken "
                                             f"over the network; play it with bot.py online or evaluate.py match", to=sid)
            return
        cfg = BotConfig(spec, server=self.url, user_id=f"{evaluate.agent_name(spec)} (agent)", game_id=game_id,
                        seed=self.seed, start_seconds=60.0)
        try:
            client = await asyncio.get_running_loop().run_in_executor(None, BotClient, cfg, self.log)
        except (FileNotFoundError, nets.CheckpointError, ValueError) as error:
            await self.sio.emit("gio_error", f"agent {spec}: {error}", to=sid)
            return

        def play():
            try:
                asyncio.run(client.run())
            except (ConnectionError, TimeoutError, ProtocolError) as error:
                self.log(f"agent {spec} in room {game_id} stopped: {error}")
        threading.Thread(target=play, daemon=True).start()

    # -- lobby ----------------------------------------------------------------------------------
    async def _set_username(self, sid, *args):
        await self.sio.emit("error_set_username", "", to=sid)

    async def _join_private(self, sid, game_id=None, user_id=None, *rest):
        if not isinstance(game_id, str) or not game_id:
            await self.sio.emit("gio_error", "join_private needs (custom_game_id, user_id)", to=sid)
            return
        if self._busy(sid, game_id):
            await self.sio.emit("gio_error", "join_private: you are already in another room or the 1v1 queue", to=sid)
            return
        room = self.rooms.setdefault(game_id, dict(players={}, force=set(), running=False))
        if room["running"]:
            await self.sio.emit("gio_error", f"game {game_id} has already started", to=sid)
            return
        room["players"][sid] = _Player(sid, str(user_id))
        self.sid_room[sid] = game_id
        self.log(f"{user_id} joined room {game_id} ({len(room['players'])} in it)")
        await self.sio.emit("queue_update", dict(numPlayers=len(room["players"])), to=sid)

    async def _set_force_start(self, sid, queue_id=None, do_force=True, *rest):
        room = self.rooms.get(self.sid_room.get(sid, ""))
        if room is None:
            await self.sio.emit("gio_error", "set_force_start: join a room first (join_private)", to=sid)
            return
        if room["running"]:
            return
        (room["force"].add if do_force else room["force"].discard)(sid)
        if len(room["players"]) >= 2 and room["force"] >= set(room["players"]):
            self._start_game(self.sid_room[sid])

    def _busy(self, sid, game_id: str | None = None) -> bool:
        """Whether ``sid`` is queued for 1v1 or in a room other than ``game_id``."""
        return any(s == sid for s, _ in self.queue_1v1) or self.sid_room.get(sid, game_id) != game_id

    async def _join_1v1(self, sid, user_id=None, *rest):
        if self._busy(sid):
            await self.sio.emit("gio_error", "join_1v1: you are already in a room or the 1v1 queue", to=sid)
            return
        self.queue_1v1.append((sid, str(user_id)))
        self.log(f"{user_id} joined the 1v1 queue ({len(self.queue_1v1)} waiting)")
        if len(self.queue_1v1) >= 2:
            (a, name_a), (b, name_b) = self.queue_1v1[:2]
            del self.queue_1v1[:2]
            game_id = f"1v1_{self.games_started}"
            self.rooms[game_id] = dict(players={a: _Player(a, name_a), b: _Player(b, name_b)}, force=set(),
                                       running=False)
            self.sid_room[a] = self.sid_room[b] = game_id
            self._start_game(game_id)

    # -- in game --------------------------------------------------------------------------------
    async def _attack(self, sid, start=None, end=None, is50=False, attack_index=None, *rest):
        player = self._player(sid)
        if player is None:
            await self.sio.emit("gio_error", "attack: you are in no game", to=sid)
            return
        if not all(isinstance(x, int) and not isinstance(x, bool) for x in (start, end)):
            await self.sio.emit("gio_error", f"attack needs (start, end, is50) with tile indices, got {start!r}, "
                                             f"{end!r}", to=sid)
            return
        # a move off the board or between tiles that are not neighbours is popped and dropped when its
        # turn comes, as on the real server (generals_env.pop_valid_move)
        player.sent = attack_index if isinstance(attack_index, int) else player.sent + 1
        player.queue.append((start, end, is50, player.sent))

    async def _clear_moves(self, sid, *args):
        player = self._player(sid)
        if player is not None and player.queue:
            player.handled = player.queue[-1][3]
            player.queue.clear()

    async def _quit(self, sid, *args):
        player = self._player(sid)
        if player is not None:
            player.alive = False   # a player who leaves or surrenders mid-game loses it

    async def _disconnect(self, sid, *args):
        await self._quit(sid)
        self.queue_1v1 = [(s, n) for s, n in self.queue_1v1 if s != sid]
        game_id = self.sid_room.get(sid, "")
        room = self.rooms.get(game_id)
        if room is not None and not room["running"]:
            room["players"].pop(sid, None)
            room["force"].discard(sid)
            if not room["players"]:   # nobody is left waiting in it
                self.rooms.pop(game_id)

    def _player(self, sid) -> _Player | None:
        room = self.rooms.get(self.sid_room.get(sid, ""))
        return None if room is None or not room["running"] else room["players"].get(sid)

    def _start_game(self, game_id: str) -> None:
        room = self.rooms[game_id]
        room["running"] = True
        self.games_started += 1
        asyncio.get_running_loop().create_task(self._run_game(game_id, list(room["players"].values())))

    def _next_action(self, env, p: int, player: _Player) -> int:
        """Pop the player's queued moves until one is valid on the board (rules section 4.4)."""
        action, move = generals_env.pop_valid_move(player.queue, p, env.owner[0].reshape(-1), env.kind[0].reshape(-1),
                                                   env.army[0].reshape(-1), env.height, env.width)
        if move is not None:
            player.handled = move[3]
        return env.pass_action if action is None else action

    async def _send_updates(self, game_id, env, players) -> None:
        for p, player in enumerate(players):
            if not player.alive:
                continue
            view = env.api_view(0, p)
            game_map = encode_map(view)
            payload = dict(turn=view["turn"], map_diff=make_diff(player.last_map, game_map),
                           cities_diff=make_diff(player.last_cities, view["cities"]), generals=view["generals"],
                           scores=view["scores"], attackIndex=player.handled)
            player.last_map, player.last_cities = game_map, view["cities"]
            if self.record:
                self.views.setdefault((game_id, p), {})[view["turn"]] = view
            if self.tamper is not None:
                payload = self.tamper(game_id, p, payload)
                if payload is None:   # the test hook dropped the connection instead
                    await self.sio.disconnect(player.sid)
                    continue
            await self.sio.emit("game_update", payload, to=player.sid)

    async def _run_game(self, game_id: str, players: list[_Player]) -> None:
        n = len(players)
        extra = {} if self.preset is None else dict(preset=self.preset)
        env = generals_env.GeneralsEnv(1, n_players=n, max_ticks=self.max_ticks, autoreset=False, rules=self.rules,
                                       seed=self.seed * 100003 + self.games_started - 1, **extra)
        env.reset()
        names = [p.name for p in players]
        self.log(f"game {game_id} started: {' vs '.join(names)} on {env.height}x{env.width}")
        for p, player in enumerate(players):
            await self.sio.emit("game_start", dict(playerIndex=p, replay_id=game_id, chat_room=f"chat_{game_id}",
                                                   team_chat_room=None, usernames=names, teams=list(range(1, n + 1))),
                                to=player.sid)
        await self._send_updates(game_id, env, players)
        winner = -1
        while True:
            await asyncio.sleep(self.tick_seconds)
            quitters = [p for p, player in enumerate(players) if not player.alive]
            if len(quitters) >= n - 1:   # everyone else left: the one still in wins
                winner = next((p for p, player in enumerate(players) if player.alive), -1)
                break
            actions = np.array([[self._next_action(env, p, player) if player.alive else env.pass_action
                                 for p, player in enumerate(players)]], dtype=np.int64)
            _, reward, terminated, truncated, info = env.step(actions)
            # the tick's board first, to the fallen too (the general they lost, taken), then who fell:
            # the last tick's update reaches everyone, clients count every tick
            await self._send_updates(game_id, env, players)
            for what, killer, victim in info["events"][0]:   # in the order they happened, each with its captor
                if what == generals_env.CAPTURE:
                    await self.sio.emit("game_lost", dict(killer=int(killer)), to=players[victim].sid)
                    players[victim].alive = False
            if terminated[0] or truncated[0]:
                winner = int(info["winner"][0])
                break
        for p, player in enumerate(players):
            if p == winner:
                await self.sio.emit("game_won", to=player.sid)
            elif player.alive:
                await self.sio.emit("game_lost", dict(killer=winner if winner >= 0 else None, draw=winner < 0),
                                    to=player.sid)
        self.results.append(dict(game_id=game_id, winner=winner, turns=int(env.tick[0]), players=names))
        self.log(f"game {game_id} ended at {tick_and_turn(int(env.tick[0]))}: "
                 f"{'a draw' if winner < 0 else names[winner] + ' won'}")
        room = self.rooms.pop(game_id)
        for sid in room["players"]:
            self.sid_room.pop(sid, None)


# =========================================================================== play in the terminal

# one scheme that cannot be misread: the words and their first letters (d is down, never right)
DIRECTIONS = {"up": generals_env.UP, "u": generals_env.UP, "right": generals_env.RIGHT, "r": generals_env.RIGHT,
              "down": generals_env.DOWN, "d": generals_env.DOWN, "left": generals_env.LEFT, "l": generals_env.LEFT}
PLAY_HELP = ("a move is TILE DIRECTION [half], e.g. 'c4 right' or 'c4 d half' (columns a.., rows 1..; "
             "directions up/down/left/right or u/d/l/r); Enter passes the tick; 'q' resigns")


def parse_move(text: str, height: int, width: int) -> int:
    """The engine action of a typed move (see PLAY_HELP); raises ValueError with what is wrong."""
    words = text.lower().split()
    if not words:
        return generals_env.pass_action(height, width)
    if len(words) not in (2, 3) or (len(words) == 3 and words[2] not in ("half", "50", "h")):
        raise ValueError(f"cannot read {text.strip()!r}: {PLAY_HELP}")
    tile, direction = words[0], words[1]
    col = ord(tile[0]) - ord("a") if tile[:1].isalpha() else -1
    row = int(tile[1:]) - 1 if tile[1:].isdigit() else -1
    if not (0 <= col < width and 0 <= row < height):
        raise ValueError(f"no tile {words[0]!r} on a {width}x{height} board (columns a-{chr(ord('a') + width - 1)}, "
                         f"rows 1-{height})")
    if direction not in DIRECTIONS:
        raise ValueError(f"unknown direction {words[1]!r}: up, down, left or right (or u, d, l, r)")
    return generals_env.encode_action(row, col, DIRECTIONS[direction], len(words) == 3, width)


def board_text(env: generals_env.GeneralsEnv, player: int) -> str:
    """The player's fogged view with column letters and row numbers (render.render_text's cells)."""
    lines = env.render(0, player).split("\n")
    header = "    " + "".join(f"  {chr(ord('a') + c)}   " for c in range(env.width))
    scores = "   ".join(f"{'you' if s['i'] == player else 'agent'} ({'AB'[s['i']]}): army {s['total']}, "
                       f"land {s['tiles']}" for s in env.scores(0))
    return "\n".join([f"{lines[0]}   {scores}", header] + [f"{r + 1:>3} {line}" for r, line in enumerate(lines[1:])])


def play_terminal(agent: str, seat: int = 0, seed: int = 0, max_ticks: int = 2000, read: Callable[[str], str] = input,
                  write: Callable[[str], None] = print, device: str = "cpu") -> dict:
    """A person plays ``seat`` against an agent spec in the terminal, one tick per line typed:
    the board is shown from the person's side (fog included) and the agent moves in the same
    tick. Returns the result: winner (-1 a draw at max_ticks), ticks, and the person's moves
    typed and carried out. Every typed line is checked; a bad one is explained and asked again."""
    if seat not in (0, 1):
        raise ValueError(f"seat must be 0 or 1, got {seat}")
    make = evaluate.agent_factory(agent, device, seed)
    env = evaluate.maps(1, seed, 0, max_ticks, memory=evaluate.needs_memory(make.channels))
    opponent = make(1, 1 - seat)
    obs, info = env.reset()
    write(f"you are {'AB'[seat]} (seat {seat}), {agent} is {'BA'[seat]}; {PLAY_HELP}")
    write(f"the board: {render.TEXT_LEGEND}")
    typed = carried_out = 0
    while info["active"][0]:
        write(board_text(env, seat))
        while True:
            try:
                line = read(f"tick {int(env.tick[0])}, your move ({'AB'[seat]})> ")
            except EOFError:
                line = "q"
            if line.strip().lower() in ("q", "quit", "resign"):
                write("you resigned")
                return dict(winner=1 - seat, ticks=int(env.tick[0]), typed=typed, carried_out=carried_out)
            try:
                mine = parse_move(line, env.height, env.width)
                break
            except ValueError as e:
                write(str(e))
        actions = np.full((1, 2), env.pass_action, dtype=np.int64)
        actions[0, seat] = mine
        opponent.place(opponent.act(env, obs, info["action_mask"]), actions)
        obs, _, _, _, info = env.step(actions)
        if mine != env.pass_action:
            typed += 1
            carried_out += int(info["illegal"][0, seat] == 0)
            if info["illegal"][0, seat]:
                write("that move was not carried out (not your tile, under 2 armies, or into a mountain)")
    winner = int(info["winner"][0])
    write(board_text(env, seat))
    write("a draw at the tick cap" if winner < 0 else "you won" if winner == seat else f"{agent} won")
    return dict(winner=winner, ticks=int(info["episode_ticks"][0]), typed=typed, carried_out=carried_out)


# =========================================================================== command line



def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="generals.io's bot API: play online, serve locally, play in the "
                                                 "terminal.")
    commands = parser.add_subparsers(dest="command", required=True)
    o = commands.add_parser("online", help="play an agent on a bot-API server")
    o.add_argument("agent", help=f"agent spec: {evaluate.AGENT_SPECS}")
    o.add_argument("--server", default=os.environ.get("GENERALS_SERVER", DEFAULT_SERVER),
                   help=f"server address (env GENERALS_SERVER; default: {DEFAULT_SERVER})")
    o.add_argument("--user-id", default=os.environ.get("GENERALS_USER_ID", ""),
                   help="the bot's secret user id (env GENERALS_USER_ID; never commit it)")
    o.add_argument("--game-id", default=os.environ.get("GENERALS_GAME_ID", ""),
                   help="custom game id (env GENERALS_GAME_ID), for --queue private")
    o.add_argument("--queue", default="private", choices=["private", "1v1"], help="a custom game or the 1v1 queue")
    o.add_argument("--username", default="", help="set the bot's name once (bot names start with '[Bot] ')")
    o.add_argument("--games", type=int, default=1, help="games to play in a row (default: 1)")
    o.add_argument("--max-game-seconds", type=float, default=3600.0,
                   help="leave a game after this long (default: 3600)")
    o.add_argument("--connect-attempts", type=int, default=3,
                   help="connection attempts, 10 s then 20 s apart (default: 3)")
    s = commands.add_parser("serve", help="a local bot-API server on the project's engine, with a page at / to "
                                          "watch replays and play against an agent")
    s.add_argument("--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1, this machine only)")
    s.add_argument("--port", type=int, default=5000, help="port to listen on, 0-65535 (default: 5000)")
    s.add_argument("--tick-seconds", type=float, default=0.5, help="seconds per tick (default: 0.5, the real game's)")
    s.add_argument("--max-ticks", type=int, default=2000, help="a game still running then ends as a draw (default: "
                                                               "2000; the paper's evaluations stop at 400)")
    s.add_argument("--preset", help="map preset: 1v1 draws real 1v1 sizes (default: the paper's 12x12)")
    p = commands.add_parser("play", help="play against an agent in the terminal")
    p.add_argument("agent", help=f"agent spec: {evaluate.AGENT_SPECS}")
    p.add_argument("--seat", type=int, default=0, choices=[0, 1], help="your seat (0 moves first on even ticks)")
    p.add_argument("--max-ticks", type=int, default=2000, help="a game still running then is a draw (default: 2000)")
    for sub in (o, s, p):
        sub.add_argument("--seed", type=int, default=0, help="seeds the maps and the agents (default: 0)")
        sub.add_argument("--threads", type=int, default=1, help="CPU threads of torch and the simulator's kernels "
                                                                "(default: 1: more only spin on these small networks)")
    for sub in (o, p):
        sub.add_argument("--device", default="cpu", help="cpu or cuda (default: cpu)")
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.error(f"--threads must be at least 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    generals_env.set_threads(args.threads)
    try:
        if args.command == "online":
            nets.check_device(args.device)
            cfg = BotConfig(args.agent, server=args.server, user_id=args.user_id, game_id=args.game_id,
                            queue=args.queue, username=args.username, games=args.games,
                            max_game_seconds=args.max_game_seconds, connect_attempts=args.connect_attempts,
                            device=args.device, seed=args.seed)
            client = BotClient(cfg)
            if cfg.queue == "private" and cfg.server == DEFAULT_SERVER:
                print(f"joining game {cfg.game_id}: watch it at http://bot.generals.io/games/{cfg.game_id}")
            asyncio.run(client.run())
        elif args.command == "serve":
            if args.tick_seconds < 0:
                raise ValueError(f"--tick-seconds must be >= 0, got {args.tick_seconds}")
            if args.max_ticks < 1:
                raise ValueError(f"--max-ticks must be at least 1, got {args.max_ticks}")
            try:  # an unknown preset fails here, not when the first game starts
                make_map_spec(args.preset, None, None, np.random.default_rng(0))
            except ValueError as e:
                raise ValueError(f"--preset {args.preset}: {e}") from None
            pipeline.stop_on_sigterm()
            log = lambda line: print(line, flush=True)  # noqa: E731
            try:
                with LocalServer(args.host, args.port, args.tick_seconds, args.max_ticks, args.seed, args.preset,
                                 log=log) as srv:
                    log(f"serving the bot API on {srv.url}, the page at {srv.url}/ (Ctrl-C or kill "
                        f"{os.getpid()} stops it)")
                    while True:
                        time.sleep(3600)
            except KeyboardInterrupt:
                log("server stopped")
                return 0
        else:
            nets.check_device(args.device)
            play_terminal(args.agent, args.seat, args.seed, args.max_ticks, device=args.device)
    except (FileNotFoundError, nets.CheckpointError, ValueError, ProtocolError, ConnectionError, TimeoutError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
