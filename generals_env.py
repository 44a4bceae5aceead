"""generals.io simulator: classic rules (2017-2019 server, replay versions 5-14), batched and fast,
and the current server's move resolver (``rules="v15"``: versions 15-16, general trades included).

The rules follow the classic game exactly (see the README): ticks, one move per player per tick,
growth after the moves (generals and owned cities +1 on even ticks, every owned tile +1 every 50
ticks), full and half moves, ties keep the defender, neutral cities start at 40-50 and never grow,
parity move priority (index order on even ticks, reverse order on odd ticks; each move is resolved
completely before the next is checked, so a move whose source was lost earlier in the tick is
skipped), general capture (the victim's land passes to the captor with armies halved rounding up,
the general tile keeps the attacker's surplus and becomes the captor's city), and fog of war
(vision = every tile within Chebyshev distance 1 of own land; fogged mountains and cities both
look like an obstacle; fogged generals look like plain fog; army and land totals are public).

One implementation serves every batch size: the per-tick work runs in numba kernels over the
batch; the maps come from maps.py (vectorised numpy over many maps at once), the pictures of a
board from render.py.

    env = GeneralsEnv(n_envs=1024, seed=0)
    obs, info = env.reset()
    obs, reward, terminated, truncated, info = env.step(actions)   # actions: (n_envs, n_players)

State layout (all players' ids 0..n_players-1, up to 16): `kind` (n_envs, H, W) int8 in
{PLAIN, MOUNTAIN, CITY, GENERAL}; `owner` int8, NEUTRAL = -1; `army` int32; `tick` (n_envs,)
int32. A GENERAL tile is always owned by its player; a captured general becomes a CITY.

Replays (``replays.py``): ``replays.load_replay`` reads the server's .gior and .gioreplay files,
``replays.play_replay`` plays one in the engine checking every move, ``replays.ReplayRecorder``
saves the engine's games as .gioreplay.
The standard APIs over it live beside it: ``gym_env.GeneralsGymEnv`` (Gymnasium, id
``gym_env:Generals-v0``) and ``pettingzoo_env.GeneralsParallelEnv`` (PettingZoo's Parallel API).

`python generals_env.py demo` prints a game between two random movers; `python bench/engine_speed.py`
measures ticks per second; `python replays.py FILE` plays a replay file. Imports maps.py and
render.py alone of the project: everything else builds on it.
"""
from __future__ import annotations

import argparse
import os
import sys

import numba
import numpy as np
from numba.core import event as numba_event
from tqdm import tqdm

import render
from maps import CITY, GENERAL, MAX_PLAYERS, MOUNTAIN, NEUTRAL, PLAIN, generate_maps, make_map_spec

UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3
DIRECTION_ROW = np.array([-1, 0, 1, 0], dtype=np.int64)
DIRECTION_COL = np.array([0, 1, 0, -1], dtype=np.int64)
RECRUIT_RATE = 2   # generals and owned cities +1 on ticks t with t % 2 == 0
FARM_RATE = 50     # every owned tile +1 on ticks t with t % 50 == 0

# Observation planes, (C, H, W) per player, int16. Army counts saturate at 32767.
OBS_PLANES = (
    "own_army",          # armies on own tiles
    "enemy_army",        # armies on visible enemy tiles
    "neutral_army",      # armies on visible neutral tiles (cities; 0 on plain land)
    "own",               # 1 on own tiles
    "enemy",             # 1 on visible enemy tiles
    "neutral",           # 1 on visible neutral, non-mountain tiles
    "mountain",          # 1 on visible mountains
    "city",              # 1 on visible cities, any owner
    "fog_obstacle",      # 1 on fogged mountains and cities (indistinguishable in fog)
    "fog",               # 1 on tiles out of vision
    "own_general",       # 1 on own general
    "enemy_general",     # 1 on a visible enemy general
    "own_total_army",    # public score, broadcast over the board
    "enemy_total_army",  # sum over all opponents, broadcast
    "own_land",          # public score, broadcast
    "enemy_land",        # sum over all opponents, broadcast
    "tick_phase",        # tick % 50: ticks since the last land bonus, broadcast
    "moves_first",       # 1 when this player's move is resolved first in the coming tick
)
N_CHANNELS = len(OBS_PLANES)
# With GeneralsEnv(memory=True) these planes follow OBS_PLANES: what the player has seen and done,
# kept by the env from the player's own views (fog-safe), cleared at every new game and set_state.
MEMORY_PLANES = (
    "tick",                 # the absolute tick, broadcast (FloBot's timing reads it)
    "move_src_trail",       # own last TRAIL_MOVES executed moves' sources: TRAIL_MOVES for the latest, 1 the oldest
    "move_dst_trail",       # the same for their destinations
    "move_half_trail",      # the same at the sources of half moves
    "ever_seen",            # 1 on tiles seen at any tick of this game, now included
    "fog_age",              # ticks since a fogged tile was last seen (0: visible or never seen)
    "remembered_enemy",     # fogged tiles an enemy owned when last seen
    "remembered_army",      # fogged tiles: their army when last seen
    "known_mountain",       # fogged tiles once seen as mountains
    "known_city",           # fogged tiles once seen as cities
    "known_enemy_general",  # the tile an enemy general was last seen on, until seen without it
    "army_gain",            # visible tiles: army gained since the last tick (where it was visible then)
    "army_loss",            # visible tiles: army lost since the last tick
)
N_MEMORY_CHANNELS = N_CHANNELS + len(MEMORY_PLANES)
TRAIL_MOVES = 8
OBS_DTYPE = np.int16
OBS_MAX = 32767  # the largest value of an observation plane: counts saturate there (int16)

# Batches of at least this many games use all numba threads; smaller ones run on one thread,
# where starting threads would cost more than it saves. On a machine shared with other busy
# processes, NUMBA_THREADING_LAYER=workqueue degrades more gracefully than the default OpenMP.
PARALLEL_MIN_ENVS = 64


def set_threads(n: int) -> int:
    """Use at most ``n`` numba threads for the batched kernels (capped at what numba started
    with, NUMBA_NUM_THREADS); returns the number in use."""
    if n < 1:
        raise ValueError(f"threads must be at least 1, got {n}")
    numba.set_num_threads(min(int(n), numba.config.NUMBA_NUM_THREADS))
    return numba.get_num_threads()


COMPILE_NOTICE = ("compiling the game engine (numba: the first run after an install or a change of its source; "
                  "about 15 s, then cached)...")
_HERE = os.path.dirname(os.path.abspath(__file__))  # this repository: whose kernels the notice is about


class CompileNotice(numba_event.Listener):
    """Says COMPILE_NOTICE once per process, on stderr, when numba starts compiling a kernel of this
    repository (the engine's, FloBot's). Numba fires "numba:compile" only when a kernel is not in its
    cache, just before compiling it, so a warm cache (every run after the first) stays silent."""

    def __init__(self):
        self.said = False

    def on_start(self, event) -> None:
        source = event.data["dispatcher"].py_func.__code__.co_filename
        if not self.said and os.path.dirname(os.path.abspath(source)) == _HERE:  # not numba's own helpers
            self.said = True
            tqdm.write(COMPILE_NOTICE, file=sys.stderr)  # above a progress bar, if one is drawn

    def on_end(self, event) -> None:
        pass


COMPILING = CompileNotice()
if __name__ != "__main__":  # run as a script, the file runs main() in the imported module: one listener
    numba_event.register("numba:compile", COMPILING)


# ----------------------------------------------------------------------------------------------
# Action encoding
# ----------------------------------------------------------------------------------------------

def encode_action(row: int, col: int, direction: int, half: bool, width: int) -> int:
    """Index of the move from (row, col) towards `direction`; `half` sends floor(army/2)."""
    return ((row * width + col) * 4 + direction) * 2 + int(half)


def pass_action(height: int, width: int) -> int:
    """The 'do nothing' action: the last index."""
    return height * width * 8


def n_actions(height: int, width: int) -> int:
    return height * width * 8 + 1


def tile_move_action(start, end, half, height: int, width: int) -> int | None:
    """The action index of a move between tiles ``start`` and ``end`` (index row*width + col, as
    in the bot API), or None if they are not integers naming orthogonal neighbours on the board."""
    if not all(isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_)) for x in (start, end)):
        return None
    start, end, n = int(start), int(end), height * width
    if not (0 <= start < n and 0 <= end < n):
        return None
    row, col = divmod(start, width)
    for direction in range(4):
        r, c = row + int(DIRECTION_ROW[direction]), col + int(DIRECTION_COL[direction])
        if 0 <= r < height and 0 <= c < width and r * width + c == end:
            return encode_action(row, col, direction, bool(half), width)
    return None


def pop_valid_move(queue, player: int, owner: np.ndarray, kind: np.ndarray, army: np.ndarray,
                   height: int, width: int):
    """The server's move queue (rules section 4.4): pop moves (start, end[, half, ...]) off the
    front of ``queue`` (a deque) until one is valid on the board, i.e. from the player's own tile
    with army >= 2 to an orthogonal neighbour on the board that is not a mountain; owner, kind
    and army are one game's (H*W,) planes. Returns (its action index, or None when the queue ran
    out; the last move popped, or None when the queue was empty)."""
    move = None
    while queue:
        move = queue.popleft()
        start, end = move[0], move[1]
        action = tile_move_action(start, end, len(move) > 2 and move[2], height, width)
        if action is not None and owner[start] == player and army[start] >= 2 and kind[end] != MOUNTAIN:
            return action, move
    return None, move


def decode_action(action: int, height: int, width: int):
    """(row, col, direction, half) of an action index, or None for pass."""
    action = int(action)
    if not 0 <= action < n_actions(height, width):
        raise ValueError(f"action {action} out of range [0, {n_actions(height, width)})")
    if action == pass_action(height, width):
        return None
    cell, direction, half = action // 8, (action // 2) % 4, bool(action % 2)
    return cell // width, cell % width, direction, half


# ----------------------------------------------------------------------------------------------
# Kernels (numba): one game per iteration of a parallel loop over the batch
# ----------------------------------------------------------------------------------------------

@numba.njit(cache=True)
def _mark_visible(owner, player, H, W, own, row_visible, visible):
    """visible[i] = 1 when tile i is within Chebyshev distance 1 of `player`'s land.

    A separable 3x3 dilation: along rows, then along columns. own, row_visible, visible are
    (H*W,) int16 scratch/outputs (int16 so that the plane arithmetic below vectorises)."""
    N = H * W
    for i in range(N):
        own[i] = owner[i] == player
    for r in range(H):
        b = r * W
        for c in range(W):
            v = own[b + c]
            if c > 0:
                v |= own[b + c - 1]
            if c < W - 1:
                v |= own[b + c + 1]
            row_visible[b + c] = v
    for i in range(N):
        v = row_visible[i]
        if i >= W:
            v |= row_visible[i - W]
        if i < N - W:
            v |= row_visible[i + W]
        visible[i] = v


@numba.njit(cache=True)
def _visible_one(owner, player, H, W):
    N = H * W
    own, row_visible, visible = np.empty((3, N), dtype=np.int16)
    _mark_visible(owner, player, H, W, own, row_visible, visible)
    return visible.astype(np.bool_)


@numba.njit(cache=True)
def _api_view_kernel(kind, owner, army, general, players, H, W, terrain, armies, city, generals):
    """The bot-API view of seat players[e] in every game e (see GeneralsEnv.api_view), written into
    terrain, armies (n, H*W) int64, city (n, H*W) bool (the visible cities) and generals (n, P)."""
    N = H * W
    own, row_visible, visible = np.empty((3, N), dtype=np.int16)
    for e in range(owner.shape[0]):
        _mark_visible(owner[e], players[e], H, W, own, row_visible, visible)
        for i in range(N):
            k = kind[e, i]
            if visible[i]:
                o = owner[e, i]
                terrain[e, i] = o if o >= 0 else (-2 if k == MOUNTAIN else -1)
                armies[e, i] = army[e, i]
                city[e, i] = k == CITY
            else:
                terrain[e, i] = -4 if (k == MOUNTAIN or k == CITY) else -3
                armies[e, i] = 0
                city[e, i] = False
        for q in range(general.shape[1]):
            g = general[e, q]
            generals[e, q] = g if g >= 0 and visible[g] else -1


RULES = ("classic", "v15")  # move order: parity alternation (replay versions 5-14), or the move resolver


@numba.njit(cache=True)
def _legal_now(e, kind, owner, army, p, a, W, H):
    """(start, end) of player p's non-pass action a, with end = -1 unless it is a legal move on
    the board as it is now (on the board, not onto a mountain, from p's tile holding 2 or more)."""
    start = a // 8
    direction = (a // 2) % 4
    r = start // W + DIRECTION_ROW[direction]
    c = start % W + DIRECTION_COL[direction]
    if r < 0 or r >= H or c < 0 or c >= W:
        return start, -1
    end = r * W + c
    if kind[e, end] == MOUNTAIN or owner[e, start] != p or army[e, start] < 2:
        return start, -1
    return start, end


CAPTURE, TRADE = 0, 1   # the kinds of event a tick reports in info["events"]


@numba.njit(cache=True)
def _record(events, e, what, a, b):
    """Append (what, a, b) to game e's events of this tick (rows in the order they happened)."""
    for r in range(events.shape[1]):
        if events[e, r, 0] < 0:
            events[e, r, 0], events[e, r, 1], events[e, r, 2] = what, a, b
            return


@numba.njit(cache=True)
def _carry_out(e, kind, owner, army, general, reward, events, p, start, end, half, N):
    """Player p's valid move from start to end: the armies leave, then fight or join (rules 4-5, 7)."""
    a_start = army[e, start]
    sent = a_start // 2 if half else a_start - 1
    army[e, start] = a_start - sent
    if owner[e, end] == p:
        army[e, end] += sent
    elif sent > army[e, end]:
        victim = owner[e, end]
        army[e, end] = sent - army[e, end]
        owner[e, end] = p
        if kind[e, end] == GENERAL:
            # General capture: all the victim's land to the captor, halved rounding up;
            # the general tile keeps the surplus and becomes the captor's city.
            kind[e, end] = CITY
            general[e, victim] = -1
            reward[e, victim] = -1.0
            _record(events, e, CAPTURE, p, victim)
            for i in range(N):
                if owner[e, i] == victim:
                    owner[e, i] = p
                    army[e, i] = (army[e, i] + 1) // 2
    else:
        army[e, end] -= sent   # a tie leaves the defender owning the tile with 0


@numba.njit(cache=True)
def _sent_and_reserve(army, e, start, half):
    """(armies that leave start, armies that stay) for a full or half move."""
    reserve = (army[e, start] + 1) // 2 if half else 1
    return army[e, start] - reserve, reserve


@numba.njit(cache=True)
def _trade_surplus(e, army, move_a, move_b, general_a, general_b):
    """Rules 6.3: what each of two moves, a onto b's general and b onto a's, would leave on the
    general it meets: (sent by a minus what general_b holds, sent by b minus what general_a holds),
    a general that a move starts from holding only that move's reserve."""
    sent_a, reserve_a = _sent_and_reserve(army, e, move_a[1], move_a[3] == 1)
    sent_b, reserve_b = _sent_and_reserve(army, e, move_b[1], move_b[3] == 1)
    held_b = reserve_b if move_b[1] == general_b else army[e, general_b]
    held_a = reserve_a if move_a[1] == general_a else army[e, general_a]
    return sent_a - held_b, sent_b - held_a


@numba.njit(cache=True)
def _trade_partner(e, owner, army, general, moves, order, used, slot, n):
    """The move resolver from version 16 (rules 6.3): (j, surplus of move i, surplus of move j) for
    the later, unused move j that trades generals with move i = order[slot] (each onto the other's
    general, both still valid, each sending more than the general it meets keeps), or (-1, 0, 0)."""
    i = order[slot]
    p, end = moves[i, 0], moves[i, 2]
    b = owner[e, end]
    if b < 0 or b == p or general[e, b] != end:
        return -1, 0, 0
    for later in range(slot + 1, n):
        j = order[later]
        if used[j] or moves[j, 0] != b or moves[j, 2] != general[e, p]:
            continue
        if owner[e, moves[j, 1]] != b or army[e, moves[j, 1]] < 2:
            continue
        surplus_i, surplus_j = _trade_surplus(e, army, moves[i], moves[j], general[e, p], end)
        if surplus_i > 0 and surplus_j > 0:
            return j, surplus_i, surplus_j
    return -1, 0, 0


@numba.njit(cache=True)
def _trade_generals(e, owner, army, general, events, move_a, move_b, surplus_a, surplus_b, N):
    """Players a and b trade generals (rules 6.3): every other tile of each goes to the other,
    halved rounding up (the two source tiles first left with their reserve); each general goes to
    the other player with the attack's surplus and becomes that player's general. Nobody dies."""
    a, start_a, b, start_b = move_a[0], move_a[1], move_b[0], move_b[1]
    general_a, general_b = general[e, a], general[e, b]
    if start_a != general_a:
        army[e, start_a] = _sent_and_reserve(army, e, start_a, move_a[3] == 1)[1]
    if start_b != general_b:
        army[e, start_b] = _sent_and_reserve(army, e, start_b, move_b[3] == 1)[1]
    for i in range(N):
        if i != general_a and i != general_b and (owner[e, i] == a or owner[e, i] == b):
            owner[e, i] = b if owner[e, i] == a else a
            army[e, i] = (army[e, i] + 1) // 2
    owner[e, general_a], army[e, general_a] = b, surplus_b
    owner[e, general_b], army[e, general_b] = a, surplus_a
    general[e, a], general[e, b] = general_b, general_a
    _record(events, e, TRADE, a, b)


@numba.njit(cache=True)
def _resolved_order(e, kind, owner, army, general, moves, n):
    """The move resolver's execution order (rules 6.2) of the n kept moves, each row of ``moves``
    (player, start, end, half, k) with k its place in the parity order; keys read on the board
    as it is at the start of the tick: defensive first, then not onto a general, then larger
    army at the start, then smaller k; a move waits for one that attacks its start tile (unless
    it is its own reverse); a cycle is broken at the first remaining move."""
    key = np.empty((n, 4), dtype=np.int64)
    for i in range(n):
        p, start, end = moves[i, 0], moves[i, 1], moves[i, 2]
        o = owner[e, end]
        key[i, 0] = 0 if o == p else 1
        key[i, 1] = 1 if o >= 0 and general[e, o] == end else 0
        key[i, 2] = -army[e, start]
        key[i, 3] = moves[i, 4]
    ranked = np.arange(n)
    for i in range(1, n):   # insertion sort by key (n <= 16)
        j = i
        while j > 0:
            a, b = ranked[j - 1], ranked[j]
            later = False
            for f in range(4):
                if key[a, f] != key[b, f]:
                    later = key[a, f] > key[b, f]
                    break
            if not later:
                break
            ranked[j - 1], ranked[j] = b, a
            j -= 1
    order = np.empty(n, dtype=np.int64)
    done = np.zeros(n, dtype=np.bool_)
    for slot in range(n):
        pick = -1
        for x in ranked:
            if done[x]:
                continue
            waits = False
            for y in range(n):
                if not done[y] and y != x and moves[y, 2] == moves[x, 1] and moves[y, 1] != moves[x, 2]:
                    waits = True
                    break
            if not waits:
                pick = x
                break
        if pick < 0:   # a cycle: every remaining move waits
            for x in ranked:
                if not done[x]:
                    pick = x
                    break
        order[slot] = pick
        done[pick] = True
    return order


@numba.njit(cache=True)
def _step_game(e, kind, owner, army, tick, general, actions, active, H, W, max_ticks,
               city_regen, rules, reward, terminated, truncated, winner, illegal, events):
    """One tick of game e (see _step_kernel_parallel)."""
    P = actions.shape[1]
    N = H * W
    pass_index = N * 8
    t = tick[e]
    for p in range(P):
        reward[e, p] = 0.0
        illegal[e, p] = 0
        events[e, p, 0], events[e, p, 1], events[e, p, 2] = -1, -1, -1
    terminated[e], truncated[e], winner[e] = False, False, -1
    if not active[e]:
        return
    # Players in parity order (index order on even ticks). Classic rules check and carry out each
    # move on the board as the players before it in the tick left it; the move resolver checks
    # them all on the start-of-tick board, then orders and executes them, and a move whose start
    # tile was taken, or weakened below 2, by an earlier move of the tick does nothing.
    moves = np.empty((P, 5), dtype=np.int64)
    n = 0
    for k in range(P):
        p = k if t % 2 == 0 else P - 1 - k
        a = actions[e, p]
        if a == pass_index:
            continue
        start, end = _legal_now(e, kind, owner, army, p, a, W, H)
        if end < 0:
            illegal[e, p] = 1
        elif rules == 0:
            _carry_out(e, kind, owner, army, general, reward, events, p, start, end, a % 2 == 1, N)
        else:
            moves[n, 0], moves[n, 1], moves[n, 2], moves[n, 3], moves[n, 4] = p, start, end, a % 2, k
            n += 1
    if rules != 0:
        order = _resolved_order(e, kind, owner, army, general, moves, n)
        used = np.zeros(n, dtype=np.bool_)   # the second move of a general trade
        for slot in range(n):
            i = order[slot]
            if used[i]:
                continue
            p, start, end = moves[i, 0], moves[i, 1], moves[i, 2]
            if owner[e, start] != p or army[e, start] < 2:
                illegal[e, p] = 1
                continue
            j, surplus_i, surplus_j = _trade_partner(e, owner, army, general, moves, order, used, slot, n)
            if j >= 0:
                used[j] = True
                _trade_generals(e, owner, army, general, events, moves[i], moves[j], surplus_i, surplus_j, N)
            else:
                _carry_out(e, kind, owner, army, general, reward, events, p, start, end, moves[i, 3] == 1, N)
    t += 1
    tick[e] = t
    recruit = t % RECRUIT_RATE == 0
    farm = t % FARM_RATE == 0
    if recruit or farm:
        for i in range(N):
            if owner[e, i] >= 0:
                if farm:
                    army[e, i] += 1
                if recruit and (kind[e, i] == CITY or kind[e, i] == GENERAL):
                    army[e, i] += 1
            elif recruit and city_regen and kind[e, i] == CITY and army[e, i] < 40:
                army[e, i] += 1
    alive, last = 0, -1
    for p in range(P):
        if general[e, p] >= 0:
            alive += 1
            last = p
    terminated[e] = alive <= 1
    truncated[e] = alive > 1 and t >= max_ticks
    winner[e] = last if alive == 1 else -1
    if alive == 1:
        reward[e, last] = 1.0


@numba.njit(cache=True, parallel=True)
def _step_kernel_parallel(kind, owner, army, tick, general, actions, active, H, W, max_ticks,
                          city_regen, rules, reward, terminated, truncated, winner, illegal, events):
    """Advance every game by one tick in place. Arrays are flat per game: kind/owner/army (n, N),
    general (n, P) tile index or -1, actions (n, P), active (n,) bool (games that already ended
    without autoreset are frozen and report nothing). Outputs: reward (n, P) float32, terminated,
    truncated (n,) bool, winner (n,) int64, illegal (n, P) int32 (1 = a non-pass action that was
    not carried out), events (n, P, 3) int64 (rows (CAPTURE, captor, victim) or (TRADE, a, b) in
    the order they happened, then -1 rows; each event uses up at least one move, so P rows always
    suffice). city_regen: the legacy rule of replay version 5 (neutral cities under 40 armies gain
    +1 on recruit ticks). rules: the index in RULES of the move order."""
    for e in numba.prange(actions.shape[0]):
        _step_game(e, kind, owner, army, tick, general, actions, active, H, W, max_ticks,
                   city_regen, rules, reward, terminated, truncated, winner, illegal, events)


@numba.njit(cache=True)
def _step_kernel_serial(kind, owner, army, tick, general, actions, active, H, W, max_ticks,
                        city_regen, rules, reward, terminated, truncated, winner, illegal, events):
    """_step_kernel_parallel on one thread, for small batches (threads cost more than they save)."""
    for e in range(actions.shape[0]):
        _step_game(e, kind, owner, army, tick, general, actions, active, H, W, max_ticks,
                   city_regen, rules, reward, terminated, truncated, winner, illegal, events)


@numba.njit(cache=True)
def _observe_game(e, kind, owner, army, tick, general, H, W, obs, mask):
    """Observations and masks of game e (see _observe_kernel_parallel)."""
    P = general.shape[1]
    N = H * W
    own, row_visible, visible = np.empty((3, N), dtype=np.int16)
    total_army = np.zeros(P, dtype=np.int64)
    land = np.zeros(P, dtype=np.int64)
    for i in range(N):
        o = owner[e, i]
        if o >= 0:
            total_army[o] += army[e, i]
            land[o] += 1
    all_army, all_land = total_army.sum(), land.sum()
    first = 0 if tick[e] % 2 == 0 else P - 1
    for p in range(P):
        _mark_visible(owner[e], p, H, W, own, row_visible, visible)
        x = obs[e, p]
        own_total = min(total_army[p], OBS_MAX)
        enemy_total = min(all_army - total_army[p], OBS_MAX)
        own_land = min(land[p], OBS_MAX)
        enemy_land = min(all_land - land[p], OBS_MAX)
        phase = tick[e] % FARM_RATE
        moves_first = 1 if p == first else 0
        for i in range(N):
            o, k, v = owner[e, i], kind[e, i], visible[i] == 1
            a = min(army[e, i], OBS_MAX)
            x[0, i] = a if o == p else 0
            x[1, i] = a if v and o >= 0 and o != p else 0
            x[2, i] = a if v and o < 0 else 0
            x[3, i] = o == p
            x[4, i] = v and o >= 0 and o != p
            x[5, i] = v and o < 0 and k != MOUNTAIN
            x[6, i] = v and k == MOUNTAIN
            x[7, i] = v and k == CITY
            x[8, i] = (not v) and (k == MOUNTAIN or k == CITY)
            x[9, i] = not v
            x[10, i] = k == GENERAL and o == p
            x[11, i] = v and k == GENERAL and o != p
            movable = o == p and army[e, i] >= 2
            r, c = i // W, i % W
            for d in range(4):
                rr = r + DIRECTION_ROW[d]
                cc = c + DIRECTION_COL[d]
                ok = movable and 0 <= rr < H and 0 <= cc < W and kind[e, rr * W + cc] != MOUNTAIN
                mask[e, p, i * 8 + 2 * d] = ok
                mask[e, p, i * 8 + 2 * d + 1] = ok
        # the public numbers and the tick phase are constant planes: filled in one go
        x[12, :] = own_total
        x[13, :] = enemy_total
        x[14, :] = own_land
        x[15, :] = enemy_land
        x[16, :] = phase
        x[17, :] = moves_first
        mask[e, p, N * 8] = True


@numba.njit(cache=True, parallel=True)
def _observe_kernel_parallel(kind, owner, army, tick, general, H, W, obs, mask):
    """Write every player's observation (n, P, C, N) int16 and action mask (n, P, N*8+1) bool."""
    for e in numba.prange(general.shape[0]):
        _observe_game(e, kind, owner, army, tick, general, H, W, obs, mask)


@numba.njit(cache=True)
def _observe_kernel_serial(kind, owner, army, tick, general, H, W, obs, mask):
    """_observe_kernel_parallel on one thread, for small batches."""
    for e in range(general.shape[0]):
        _observe_game(e, kind, owner, army, tick, general, H, W, obs, mask)


@numba.njit(cache=True)
def _memory_game(e, kind, owner, army, tick, H, W, seen_tick, last_owner, last_army, known_kind, prev_army,
                 trail, obs):
    """Memory planes of game e for every player (planes N_CHANNELS.. of obs), from what each player
    sees now and its memory, which is then brought up to date (see _memory_kernel)."""
    P = seen_tick.shape[1]
    N = H * W
    own, row_visible, visible = np.empty((3, N), dtype=np.int16)
    t = tick[e]
    c0 = N_CHANNELS
    for p in range(P):
        _mark_visible(owner[e], p, H, W, own, row_visible, visible)
        x = obs[e, p]
        x[c0, :] = min(t, OBS_MAX)
        for j in range(1, 4):
            x[c0 + j, :] = 0
        for m in range(TRAIL_MOVES):   # trail[e, p, m] = (source, destination, half), m = 0 the latest
            src = trail[e, p, m, 0]
            if src < 0:
                continue
            rank = TRAIL_MOVES - m
            x[c0 + 1, src] = max(x[c0 + 1, src], rank)
            x[c0 + 2, trail[e, p, m, 1]] = max(x[c0 + 2, trail[e, p, m, 1]], rank)
            if trail[e, p, m, 2] == 1:
                x[c0 + 3, src] = max(x[c0 + 3, src], rank)
        for i in range(N):
            v = visible[i] == 1
            if v:
                a_now = army[e, i]
                before = prev_army[e, p, i]
                x[c0 + 11, i] = min(max(a_now - before, 0), OBS_MAX) if before >= 0 else 0
                x[c0 + 12, i] = min(max(before - a_now, 0), OBS_MAX) if before >= 0 else 0
                prev_army[e, p, i] = a_now
                seen_tick[e, p, i] = t
                last_owner[e, p, i] = owner[e, i]
                last_army[e, p, i] = a_now
                known_kind[e, p, i] = kind[e, i]
            else:
                x[c0 + 11, i] = 0
                x[c0 + 12, i] = 0
                prev_army[e, p, i] = -1
            seen = seen_tick[e, p, i] >= 0
            fogged = seen and not v
            k = known_kind[e, p, i]
            x[c0 + 4, i] = seen
            x[c0 + 5, i] = min(t - seen_tick[e, p, i], OBS_MAX) if fogged else 0
            x[c0 + 6, i] = fogged and last_owner[e, p, i] >= 0 and last_owner[e, p, i] != p
            x[c0 + 7, i] = min(last_army[e, p, i], OBS_MAX) if fogged else 0
            x[c0 + 8, i] = fogged and k == MOUNTAIN
            x[c0 + 9, i] = fogged and k == CITY
            x[c0 + 10, i] = seen and k == GENERAL and last_owner[e, p, i] != p


@numba.njit(cache=True, parallel=True)
def _memory_kernel_parallel(kind, owner, army, tick, H, W, seen_tick, last_owner, last_army, known_kind,
                            prev_army, trail, obs):
    """Write the memory planes of every game and player into obs (n, P, C, N) and update the memory:
    seen_tick, last_owner, last_army, known_kind, prev_army (n, P, N) (-1: never seen / not visible
    last tick) and the move trail (n, P, TRAIL_MOVES, 3)."""
    for e in numba.prange(tick.shape[0]):
        _memory_game(e, kind, owner, army, tick, H, W, seen_tick, last_owner, last_army, known_kind, prev_army,
                     trail, obs)


@numba.njit(cache=True)
def _memory_kernel_serial(kind, owner, army, tick, H, W, seen_tick, last_owner, last_army, known_kind,
                          prev_army, trail, obs):
    """_memory_kernel_parallel on one thread, for small batches."""
    for e in range(tick.shape[0]):
        _memory_game(e, kind, owner, army, tick, H, W, seen_tick, last_owner, last_army, known_kind, prev_army,
                     trail, obs)


@numba.njit(cache=True)
def _seed_numba(seed):
    np.random.seed(seed)


@numba.njit(cache=True)
def _random_legal_kernel(mask, out):
    """out[e, p] = a uniformly random True index of mask[e, p] (pass included)."""
    n, P, A = mask.shape
    for e in range(n):
        for p in range(P):
            count = 0
            for a in range(A):
                count += mask[e, p, a]
            pick = np.random.randint(count)
            for a in range(A):
                if mask[e, p, a]:
                    if pick == 0:
                        out[e, p] = a
                        break
                    pick -= 1


class RandomLegalMover:
    """Picks a uniformly random legal action (pass included) for every game and seat."""

    def __init__(self, seed: int = 0):
        _seed_numba(seed)

    def __call__(self, action_mask: np.ndarray) -> np.ndarray:
        out = np.empty(action_mask.shape[:2], dtype=np.int64)
        _random_legal_kernel(action_mask, out)
        return out


# ----------------------------------------------------------------------------------------------
# The batched environment
# ----------------------------------------------------------------------------------------------

class GeneralsEnv:
    """`n_envs` games of generals.io stepped together.

    Args:
        n_envs: games in the batch.
        height, width: board size (default 12x12; with preset "1v1", drawn once if not given).
        n_players: 2 to 16 (the experiments use 2).
        max_ticks: games still running at this tick end as truncated draws (reward 0).
        preset: None (the paper's 12x12 maps) or "1v1" (real generals.io 1v1 statistics).
        seed: seeds map generation; the same seed gives the same maps and, with the same
            actions, the same trajectory.
        autoreset: when a game ends, its slot starts a new game at once; the returned obs and
            action mask are then the new game's, while reward/terminated/truncated/winner describe
            the game that ended (the vector-env convention). Without autoreset an ended game is
            frozen: later steps leave it unchanged and report nothing for it (info["active"] is
            False) until reset() once every game has ended.
        city_regen: the legacy rule of replay version 5 (neutral cities under 40 regrow), only
            for replaying such files.
        rules: the order of a tick's moves. "classic" (the paper's, replay versions 5-14):
            players move in index order on even ticks and in reverse on odd ticks, each move
            checked on the board as the earlier ones left it. "v15" (the current server's move
            resolver, replay versions 15 and up): every move is checked on the board at the start
            of the tick, then moves onto one's own tiles go first, then moves not onto a general,
            then larger source armies; a move that attacks another move's source tile goes before
            it; two players who would each capture the other's general in the tick trade
            generals instead (each takes the other's land, halved, and the game goes on).

    step() returns obs (n_envs, n_players, N_CHANNELS, H, W) int16, reward (n_envs, n_players)
    float32 (+1 winner, -1 loser at the tick it dies, 0 otherwise), terminated and truncated
    (n_envs,) bool, and info with "action_mask" (n_envs, n_players, n_actions) bool, "winner"
    (n_envs,) int (-1 if none), "illegal" (n_envs, n_players) int32 (a non-pass action that was
    not carried out: not your tile, under 2 armies, into a mountain, off the board, or a source
    lost earlier in the tick), "events" (n_envs, n_players, 3) int64 (the tick's general captures
    (CAPTURE, captor, victim) and trades (TRADE, a, b), in the order they happened, then rows of -1)
    and "episode_ticks" (n_envs,) (length of a game that ended, else 0).
    """

    def __init__(self, n_envs: int = 1, height: int | None = None, width: int | None = None,
                 n_players: int = 2, max_ticks: int = 1000, preset: str | None = None,
                 seed: int | None = None, autoreset: bool = True, city_regen: bool = False,
                 memory: bool = False, rules: str = "classic"):
        if not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
        if not 2 <= n_players <= MAX_PLAYERS:
            raise ValueError(f"n_players must be in 2..{MAX_PLAYERS}, got {n_players}")
        for name, side in (("height", height), ("width", width)):
            if side is not None and (not isinstance(side, (int, np.integer)) or side < 2):
                raise ValueError(f"{name} must be an integer >= 2, got {side!r}")
        if max_ticks < 1:
            raise ValueError(f"max_ticks must be >= 1, got {max_ticks}")
        self.rng = np.random.default_rng(seed)
        self.map_spec = make_map_spec(preset, height, width, self.rng)
        self.n_envs, self.n_players, self.max_ticks = int(n_envs), n_players, max_ticks
        if rules not in RULES:
            raise ValueError(f"rules must be one of {', '.join(RULES)}, got {rules!r}")
        self.preset, self.autoreset, self.city_regen, self.rules = preset, autoreset, city_regen, rules
        self.height, self.width = self.map_spec.height, self.map_spec.width
        self.n_tiles = self.height * self.width
        self.n_actions = n_actions(self.height, self.width)
        self.pass_action = pass_action(self.height, self.width)
        n, N = self.n_envs, self.n_tiles
        self._kind = np.zeros((n, N), dtype=np.int8)
        self._owner = np.full((n, N), NEUTRAL, dtype=np.int8)
        self._army = np.zeros((n, N), dtype=np.int32)
        self._general = np.full((n, n_players), -1, dtype=np.int64)
        self.tick = np.zeros(n, dtype=np.int32)
        self._active = np.ones(n, dtype=np.bool_)   # False: ended, waiting for reset (no autoreset)
        self._map_pool = None
        self._needs_reset = True
        self.memory = bool(memory)
        self.n_channels = N_MEMORY_CHANNELS if self.memory else N_CHANNELS
        if self.memory:  # see MEMORY_PLANES and _memory_kernel_parallel
            self._seen_tick = np.full((n, n_players, N), -1, dtype=np.int32)
            self._last_owner = np.full((n, n_players, N), NEUTRAL, dtype=np.int8)
            self._last_army = np.zeros((n, n_players, N), dtype=np.int32)
            self._known_kind = np.full((n, n_players, N), -1, dtype=np.int8)
            self._prev_army = np.full((n, n_players, N), -1, dtype=np.int32)
            self._trail = np.full((n, n_players, TRAIL_MOVES, 3), -1, dtype=np.int64)

    # -- read-only board views (n_envs, H, W) ----------------------------------------------------
    @property
    def kind(self):
        return self._kind.reshape(self.n_envs, self.height, self.width)

    @property
    def owner(self):
        return self._owner.reshape(self.n_envs, self.height, self.width)

    @property
    def army(self):
        return self._army.reshape(self.n_envs, self.height, self.width)

    @property
    def generals(self):
        """(n_envs, n_players) flat tile index of each living general, -1 once captured."""
        return self._general

    # -- reset and state -------------------------------------------------------------------------
    def reset(self, seed: int | None = None):
        """Start a new game in every slot. Returns (obs, info)."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._map_pool = None
        self._load_maps(np.arange(self.n_envs))
        self._needs_reset = False
        return self._observe(empty_info=True)

    def _draw_maps(self, count):
        """Take `count` maps from a pool refilled in batches (generation is vectorised)."""
        if self._map_pool is None or len(self._map_pool[0]) < count:
            fresh = generate_maps(self.map_spec, max(count, 64), self.n_players, self.rng)
            if self._map_pool is not None:
                fresh = tuple(np.concatenate([old, new]) for old, new in zip(self._map_pool, fresh))
            self._map_pool = fresh
        taken = tuple(a[:count] for a in self._map_pool)
        self._map_pool = tuple(a[count:] for a in self._map_pool)
        return taken

    def _load_maps(self, env_indices):
        kind, owner, army = self._draw_maps(len(env_indices))
        self._kind[env_indices], self._owner[env_indices], self._army[env_indices] = kind, owner, army
        self.tick[env_indices] = 0
        self._general[env_indices] = self._find_generals(kind, owner)
        self._active[env_indices] = True
        self._forget(env_indices)

    def _forget(self, env_indices):
        """Clear the memory of these games (a new game starts with nothing seen or done)."""
        if self.memory:
            for array, empty in ((self._seen_tick, -1), (self._last_owner, NEUTRAL), (self._last_army, 0),
                                 (self._known_kind, -1), (self._prev_army, -1), (self._trail, -1)):
                array[env_indices] = empty

    def _find_generals(self, kind, owner):
        general = np.full((len(kind), self.n_players), -1, dtype=np.int64)
        games, tiles = np.nonzero(kind == GENERAL)
        general[games, owner[games, tiles]] = tiles
        return general

    def set_state(self, kind, owner, army, tick):
        """Replace the whole batch state. kind, owner, army: (n_envs, H, W); tick: (n_envs,).

        Generals are read from the GENERAL tiles (each must be owned, one per player at most);
        a player with no GENERAL tile is dead."""
        shape = (self.n_envs, self.height, self.width)
        arrays = {}
        for name, value, dtype in (("kind", kind, np.int8), ("owner", owner, np.int8),
                                   ("army", army, np.int32)):
            value = np.asarray(value)
            if value.shape != shape:
                raise ValueError(f"set_state: {name} must have shape {shape}, got {value.shape}")
            if not np.issubdtype(value.dtype, np.integer):
                raise ValueError(f"set_state: {name} must be an integer array, got {value.dtype}")
            arrays[name] = value.astype(dtype).reshape(self.n_envs, self.n_tiles)
        tick = np.asarray(tick)
        if tick.shape != (self.n_envs,) or not np.issubdtype(tick.dtype, np.integer):
            raise ValueError(f"set_state: tick must be an integer array of shape ({self.n_envs},)")
        k, o, a = arrays["kind"], arrays["owner"], arrays["army"]
        if not np.isin(k, (PLAIN, MOUNTAIN, CITY, GENERAL)).all():
            raise ValueError("set_state: kind values must be PLAIN, MOUNTAIN, CITY or GENERAL")
        if ((o < NEUTRAL) | (o >= self.n_players)).any():
            raise ValueError(f"set_state: owner values must be in -1..{self.n_players - 1}")
        if (a < 0).any():
            raise ValueError("set_state: army must be >= 0")
        if ((k == MOUNTAIN) & ((o != NEUTRAL) | (a != 0))).any():
            raise ValueError("set_state: mountains must be neutral with 0 army")
        if ((k == GENERAL) & (o == NEUTRAL)).any():
            raise ValueError("set_state: every GENERAL tile must be owned")
        counts = np.zeros((self.n_envs, self.n_players), dtype=np.int64)
        games, tiles = np.nonzero(k == GENERAL)
        np.add.at(counts, (games, o[games, tiles]), 1)
        if (counts > 1).any():
            raise ValueError("set_state: a player has more than one GENERAL tile")
        self._kind[:], self._owner[:], self._army[:] = k, o, a
        self.tick[:] = tick
        self._general[:] = self._find_generals(k, o)
        self._active[:] = True
        self._needs_reset = False
        self._forget(np.arange(self.n_envs))  # the history that led here is unknown
        return self._observe(empty_info=True)

    def get_state(self) -> dict:
        """Copies of the batch state: kind, owner, army (n_envs, H, W), tick, generals."""
        return dict(kind=self.kind.copy(), owner=self.owner.copy(), army=self.army.copy(),
                    tick=self.tick.copy(), generals=self._general.copy())

    # -- stepping --------------------------------------------------------------------------------
    def _check_actions(self, actions):
        actions = np.asarray(actions)
        if actions.shape != (self.n_envs, self.n_players):
            raise ValueError(f"actions must have shape (n_envs, n_players) = "
                             f"{(self.n_envs, self.n_players)}, got {actions.shape}")
        if not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"actions must be integers, got dtype {actions.dtype}")
        if actions.size and (actions.min() < 0 or actions.max() >= self.n_actions):
            raise ValueError(f"actions must be in [0, {self.n_actions}), got values in "
                             f"[{actions.min()}, {actions.max()}]")
        return np.ascontiguousarray(actions, dtype=np.int64)

    def step(self, actions):
        """Play one tick in every game. See the class docstring for the returned values."""
        if self._needs_reset:
            raise RuntimeError("call reset() or set_state() before step()")
        actions = self._check_actions(actions)
        n, P = self.n_envs, self.n_players
        reward = np.empty((n, P), dtype=np.float32)
        terminated = np.empty(n, dtype=np.bool_)
        truncated = np.empty(n, dtype=np.bool_)
        winner = np.empty(n, dtype=np.int64)
        illegal = np.empty((n, P), dtype=np.int32)
        events = np.empty((n, P, 3), dtype=np.int64)
        step_kernel = _step_kernel_parallel if self.n_envs >= PARALLEL_MIN_ENVS else _step_kernel_serial
        step_kernel(self._kind, self._owner, self._army, self.tick, self._general, actions,
                    self._active, self.height, self.width, self.max_ticks, self.city_regen,
                    RULES.index(self.rules), reward, terminated, truncated, winner, illegal, events)
        if self.memory:
            self._remember_moves(actions, illegal)
        done = terminated | truncated
        episode_ticks = np.where(done, self.tick, 0)
        if done.any():
            if self.autoreset:
                self._load_maps(np.flatnonzero(done))
            else:
                self._active &= ~done
                self._needs_reset = not self._active.any()
        obs, info = self._observe()
        info.update(winner=winner, illegal=illegal, events=events, episode_ticks=episode_ticks,
                    active=self._active.copy())
        return obs, reward, terminated, truncated, info

    def _remember_moves(self, actions, illegal):
        """Push every executed move (not a pass, not refused) onto its player's trail."""
        moved = (actions != self.pass_action) & (illegal == 0) & self._active[:, None]
        if not moved.any():
            return
        games, players = np.nonzero(moved)
        a = actions[games, players]
        source, direction = a // 8, (a // 2) % 4
        destination = ((source // self.width + DIRECTION_ROW[direction]) * self.width
                       + source % self.width + DIRECTION_COL[direction])
        self._trail[games, players, 1:] = self._trail[games, players, :-1]
        self._trail[games, players, 0] = np.stack([source, destination, a % 2], axis=1)

    def _observe(self, empty_info=False):
        n, P, N = self.n_envs, self.n_players, self.n_tiles
        obs = np.empty((n, P, self.n_channels, N), dtype=OBS_DTYPE)
        mask = np.empty((n, P, self.n_actions), dtype=np.bool_)
        observe_kernel = (_observe_kernel_parallel if self.n_envs >= PARALLEL_MIN_ENVS
                          else _observe_kernel_serial)
        observe_kernel(self._kind, self._owner, self._army, self.tick, self._general,
                       self.height, self.width, obs, mask)
        if self.memory:
            memory_kernel = _memory_kernel_parallel if n >= PARALLEL_MIN_ENVS else _memory_kernel_serial
            memory_kernel(self._kind, self._owner, self._army, self.tick, self.height, self.width, self._seen_tick,
                          self._last_owner, self._last_army, self._known_kind, self._prev_army, self._trail, obs)
        info = {"action_mask": mask}
        if empty_info:
            info.update(winner=np.full(n, -1), illegal=np.zeros((n, P), dtype=np.int32),
                        events=np.full((n, P, 3), -1, dtype=np.int64),
                        episode_ticks=np.zeros(n, dtype=np.int32), active=self._active.copy())
        return obs.reshape(n, P, self.n_channels, self.height, self.width), info

    # -- views -----------------------------------------------------------------------------------
    def visible(self, env_index: int, player: int) -> np.ndarray:
        """(H, W) bool: the tiles `player` sees in game `env_index`."""
        self._check_seat(env_index, player)
        return _visible_one(self._owner[env_index], player, self.height,
                            self.width).reshape(self.height, self.width)

    def scores(self, env_index: int):
        """Public scores of one game: [{total, tiles, i, dead}] per player."""
        owner, army = self._owner[env_index], self._army[env_index]
        return [dict(total=int(army[owner == p].sum()), tiles=int((owner == p).sum()), i=p,
                     dead=bool(self._general[env_index, p] < 0)) for p in range(self.n_players)]

    def api_view(self, env_index: int, player: int) -> dict:
        """The view of `player` in the generals.io bot-API encoding.

        terrain: >=0 owner, -1 empty (visible neutral, cities included), -2 mountain, -3 fog,
        -4 fog obstacle (a fogged mountain or city); armies 0 in fog; cities = the visible cities;
        generals[q] = q's general tile when visible, else -1. Lists are row-major (i = row*W+col).
        """
        self._check_seat(env_index, player)
        views = self.api_views([player], games=[env_index])
        return dict(turn=int(self.tick[env_index]), width=self.width, height=self.height,
                    armies=views["armies"][0].tolist(), terrain=views["terrain"][0].tolist(),
                    cities=np.flatnonzero(views["city"][0]).tolist(), generals=views["generals"][0].tolist(),
                    scores=self.scores(env_index))

    def api_views(self, players, games=None) -> dict:
        """Batched ``api_view``: seat players[i] of game games[i] (default: every game in order), in
        one kernel call -> terrain, armies (G, H*W) int64, city (G, H*W) bool (the visible cities),
        generals (G, n_players) int64 for those G games; no scores."""
        state = (self._kind, self._owner, self._army, self._general)
        if games is not None:
            games = np.asarray(games, dtype=np.int64)
            state = tuple(a[games] for a in state)
        G, N = len(state[0]), self.height * self.width
        players = np.asarray(players, dtype=np.int64)
        if players.shape != (G,) or players.min() < 0 or players.max() >= self.n_players:
            raise ValueError(f"players must be ({G},) seats in [0, {self.n_players}), got {players!r}")
        views = dict(terrain=np.empty((G, N), dtype=np.int64), armies=np.empty((G, N), dtype=np.int64),
                     city=np.empty((G, N), dtype=np.bool_), generals=np.empty((G, self.n_players), dtype=np.int64))
        _api_view_kernel(*state, players, self.height, self.width, views["terrain"], views["armies"], views["city"],
                         views["generals"])
        return views

    def _check_seat(self, env_index, player):
        if not 0 <= env_index < self.n_envs:
            raise ValueError(f"env_index {env_index} out of range [0, {self.n_envs})")
        if not 0 <= player < self.n_players:
            raise ValueError(f"player {player} out of range [0, {self.n_players})")

    def render(self, env_index: int = 0, player: int | None = None) -> str:
        """Text board of one game; with `player`, that player's fogged view.

        Each tile is 5 characters: owner letter (A, B, ... ; '.' neutral), then the army,
        '#' for mountains, 'C'/'G' suffix for cities and generals, '?' fog, '%' fog obstacle."""
        return render.render_text(self._board(env_index), self._view(env_index, player))

    def _view(self, env_index, player):
        return None if player is None else self.visible(env_index, player)

    def _board(self, env_index):
        return dict(kind=self.kind[env_index], owner=self.owner[env_index],
                    army=self.army[env_index], tick=int(self.tick[env_index]))

    def render_rgb(self, env_index: int = 0, player: int | None = None) -> np.ndarray:
        """(height_px, width_px, 3) uint8 image of one game in the look of generals.io."""
        return render.render_rgb(self._board(env_index), self._view(env_index, player))




# ----------------------------------------------------------------------------------------------
# The agent interface: every player of batched games, scripted or learned (nets.py, flobot.py)
# ----------------------------------------------------------------------------------------------

def seats_array(seats, n_envs: int) -> np.ndarray:
    """Normalise ``seats`` (an int, a sequence of k ints, or an (n_envs, k) array) to (n_envs, k) int64."""
    if isinstance(seats, (int, np.integer)) or (isinstance(seats, np.ndarray) and seats.ndim == 0):
        return np.full((n_envs, 1), int(seats), dtype=np.int64)
    arr = np.asarray(seats, dtype=np.int64)
    if arr.ndim == 1:
        arr = np.broadcast_to(arr[None, :], (n_envs, arr.shape[0]))
    if arr.ndim != 2 or arr.shape[0] != n_envs or arr.shape[1] < 1:
        raise ValueError(f"seats must be an int, a sequence of ints or an (n_envs, k) array; "
                         f"got shape {arr.shape} for n_envs={n_envs}")
    return np.ascontiguousarray(arr)


class Agent:
    """Plays some seats of every game of a batched env. Networks, pools, HASP (nets.py), FloBot
    and the scripted players (flobot.py) and PPO's training opponents all speak this API; it
    needs numpy only.

    ``Agent(n_envs, seats)``: ``seats`` is an int (that player in every game), a sequence of k
    ints (those players in every game) or an (n_envs, k) array (per game, e.g. alternated).
    ``act(env, obs, action_mask, active=None)`` -> (n_envs, k) int64 actions for the agent's
    seats, where obs (n_envs, n_players, *obs_shape) and action_mask (n_envs, n_players, A)
    are the env's latest; ``active`` (n_envs,) bool limits the work to those games, the others
    get the last action index (generals' pass). Scripted agents read the game state from ``env``.
    ``place(actions, full)`` writes them into an (n_envs, n_players) array.
    ``games_ended(ended)`` is called after every step with the (n_envs,) games that just ended;
    ``reset(env_indices)`` forgets per-game state.
    """

    def __init__(self, n_envs: int, seats):
        self.n_envs = int(n_envs)
        if self.n_envs <= 0:
            raise ValueError("n_envs must be positive")
        self.seat_array = seats_array(seats, self.n_envs)
        self.seats = [tuple(int(p) for p in row) for row in self.seat_array]
        self.k = self.seat_array.shape[1]

    def act(self, env, obs, action_mask, active=None) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def place(self, actions: np.ndarray, full: np.ndarray) -> np.ndarray:
        full[np.arange(self.n_envs)[:, None], self.seat_array] = actions
        return full

    def games_ended(self, ended: np.ndarray) -> None:
        pass

    def reset(self, env_indices=None) -> None:
        pass

    def _one_seat(self, obs, action_mask, active) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For one-seat agents: (games to act in, their obs, their masks, a pass-filled (n_envs, 1) output)."""
        if self.k != 1:
            raise ValueError(f"{type(self).__name__} plays one seat per game, got {self.k}")
        games = np.arange(self.n_envs) if active is None else np.flatnonzero(active)
        seat = self.seat_array[games, 0]
        out = np.full((self.n_envs, 1), action_mask.shape[-1] - 1, dtype=np.int64)
        return games, obs[games, seat], action_mask[games, seat], out





# ----------------------------------------------------------------------------------------------
# CLI: a demo
# ----------------------------------------------------------------------------------------------

def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=["demo"], help="demo: a game of random movers, printed")
    parser.add_argument("--seed", type=int, default=0, help="seed (default: 0)")
    parser.add_argument("--preset", default=None, choices=[None, "1v1"], help="map preset")
    args = parser.parse_args(argv)
    env = GeneralsEnv(1, seed=args.seed, preset=args.preset, autoreset=False)
    mover = RandomLegalMover(args.seed)
    obs, info = env.reset()
    for _ in range(100):
        obs, reward, terminated, truncated, info = env.step(mover(info["action_mask"]))
        if terminated[0] or truncated[0]:
            break
    print(env.render(0))
    return 0


if __name__ == "__main__":
    import generals_env  # the module replays.py and the rest import: one engine, one compile notice
    sys.exit(generals_env.main())
