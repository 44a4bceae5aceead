"""FloBot (2017): a faithful Python port of the scripted generals.io bot, plus scripted agents.

Port of FloBot by Florian Langeder, https://github.com/flo-lan/generals.io-Bot, commit
91ac659 (2017-03-01; logic of 13b7fb3), licensed under the Apache License, Version 2.0
(http://www.apache.org/licenses/LICENSE-2.0). This file is a derivative work: it was written
from scratch in Python from the behavioural specification ``docs/flobot_spec.md``
(section numbers "§N" and quirks "Qn" below refer to it) and reproduces the original's
behaviour, quirks included. Changes from the original: it runs in-process against a
simulator instead of a socket.io client; ``collectTurnsLeft`` is per bot instance and
reset for every game (spec A6); an empty DISCOVER-1 search is a no-op instead of a crash
(Q12); SPREAD uses a stable sort (A4).

Contents
--------
* ``FloBot(player_index, width, height)`` with ``update(turn, armies, terrain, cities,
  generals) -> [(start, end), ...]``: the bot itself, a pure function of the bot-API view
  and its own state. The returned moves are what the original would send with
  ``attack(start, end)`` during that update, in order, including self-moves (Q4), the
  phantom ``(None, None)`` after the opening (Q3) and non-adjacent moves (Q14).
* ``FloBotAgent``, ``RandomAgent``, ``IdleAgent``: batched agents for ``generals_env``
  speaking the project's agent API (``generals_env.Agent``: ``act(env, obs, action_mask, active)``),
  see their docstrings.
* ``python flobot.py bench`` (FloBot updates per second); games against any opponent are
  ``python evaluate.py match flobot OPPONENT``.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from collections import deque

import numba
import numpy as np

import generals_env

# --------------------------------------------------------------------------------------
# constants (§12)
# --------------------------------------------------------------------------------------
INITIAL_WAIT_TURNS = 23
DISCOVER1_RADIUS = (INITIAL_WAIT_TURNS + 1) // 2 + 1          # 13
DISCOVER2_DEPTH = math.ceil((INITIAL_WAIT_TURNS + 1) / 2 / 2)  # 6
REINFORCEMENT_INTERVAL = 50
SPREADING_TIMES = 4
ATTACK_TURNS_BEFORE_REINFORCEMENTS = 10
COLLECT_TURNS = 20

EMPTY, MOUNTAIN_T, FOG, FOG_OBSTACLE, OFF_LIMITS = -1, -2, -3, -4, -5

# --------------------------------------------------------------------------------------
# uniform-cost search (§7.3) on the binary heap of code42day-binary-heap 2.2.0 (§7.4), in numba
# --------------------------------------------------------------------------------------
# ``heap`` is an int64 array whose slot 0 is unused; the n items (tiles) live in slots 1..n.
# The tile in slot i comes before the one in slot j iff it is ``_before`` it (strict), and
# swaps happen only on strict comparisons.  This order differs from Python's heapq (which
# sifts a popped hole down to a leaf and then back up), so ties come out differently;
# FloBot's path choices depend on it.  A tile's priority is its cost so far g (== f up to
# the constant heuristic, §7.3), then more armies first.

@numba.njit(cache=True)
def _before(g, armies, a, b):
    return g[a] < g[b] or (g[a] == g[b] and armies[a] > armies[b])


@numba.njit(cache=True)
def heap_push(heap, n, g, armies, x):
    """Push tile x onto the n-item heap; -> n + 1."""
    n += 1
    heap[n] = x
    k = n
    while k > 1:
        p = k >> 1
        if _before(g, armies, x, heap[p]):
            heap[k] = heap[p]
            heap[p] = x
            k = p
        else:
            break
    return n


@numba.njit(cache=True)
def _sift_down(heap, n, g, armies, k):
    while True:
        m = k
        left = k << 1
        if left <= n and _before(g, armies, heap[left], heap[m]):
            m = left
        right = left + 1
        if right <= n and _before(g, armies, heap[right], heap[m]):
            m = right
        if m == k:
            return
        heap[k], heap[m] = heap[m], heap[k]
        k = m


@numba.njit(cache=True)
def heap_pop(heap, n, g, armies):
    """Pop the top of the n-item heap (n >= 1): the last item moves to the root and sifts
    down. -> (top, n - 1)."""
    top = heap[1]
    if n > 1:
        heap[1] = heap[n]
        _sift_down(heap, n - 1, g, armies, 1)
    return top, n - 1


@numba.njit(cache=True)
def _ucs_kernel(start, is_end, neighbours, walk, cost, armies):
    """The tile path [start, ..., end] to the first tile of ``is_end`` that the search pops, or
    an empty array. neighbours (N, 4) int64 (up, right, down, left; -1 off the board), walk,
    is_end (N,) bool, cost (N,) int64: the cost of entering a tile, armies (N,) int64."""
    size = len(walk)
    g = np.zeros(size, dtype=np.int64)
    seen = np.zeros(size, dtype=np.bool_)
    closed = np.zeros(size, dtype=np.bool_)
    parent = np.full(size, -1, dtype=np.int64)
    heap = np.empty(size + 2, dtype=np.int64)  # every tile is pushed at most once (seen), the start once
    heap[1], n = start, 1
    while n > 0:
        u, n = heap_pop(heap, n, g, armies)
        if is_end[u]:
            length = 1
            v = u
            while v != start:
                v = parent[v]
                length += 1
            path = np.empty(length, dtype=np.int64)
            for i in range(length - 1, -1, -1):
                path[i] = u
                u = parent[u]
            return path
        closed[u] = True
        for d in range(4):
            v = neighbours[u, d]
            if v < 0 or closed[v] or not walk[v]:
                continue
            g2 = g[u] + cost[v]
            if not seen[v]:
                seen[v] = True
                parent[v] = u
                g[v] = g2
                n = heap_push(heap, n, g, armies, v)
            elif g2 < g[v]:  # never fires with a constant heuristic (§7.3); then the heap is rebuilt
                parent[v] = u
                g[v] = g2
                for k in range((n + 1) // 2, 0, -1):
                    _sift_down(heap, n, g, armies, k)
    return np.empty(0, dtype=np.int64)


@numba.njit(cache=True)
def _best_values_kernel(depth, neighbours, walk, capture):
    """V (N,) int64 after ``depth`` rounds of V[s] = max(V[s], max over walkable neighbours n
    of capture[n] + V[n]): the value of best(s, depth) for every tile (§6.2)."""
    values = np.zeros(len(walk), dtype=np.int64)
    for _ in range(depth):
        new = values.copy()
        for s in range(len(walk)):
            m = values[s]
            for d in range(4):
                n = neighbours[s, d]
                if n >= 0 and walk[n] and capture[n] + values[n] > m:
                    m = capture[n] + values[n]
            new[s] = m
        values = new
    return values


# --------------------------------------------------------------------------------------
# FloBot
# --------------------------------------------------------------------------------------
def _to_list(a):
    if isinstance(a, list):
        return a
    tl = getattr(a, "tolist", None)
    return tl() if tl is not None else list(a)


class FloBot:
    """One FloBot player for one game (all state is per instance).

    ``bot.update(turn, armies, terrain, cities, generals)`` runs one tick of the original's
    procedure (§5) on the bot-API view of tick ``turn`` (call it for turn >= 1) and returns
    the list of ``(start, end)`` moves it sends, in order.  ``armies``/``terrain`` are
    sequences of length ``width*height`` (lists or numpy arrays), ``cities`` the visible
    city indices, ``generals`` one entry per player (tile index or -1).  The bot never
    looks at anything else.  The phantom move after DISCOVER-1 is ``(None, None)``.

    State (read-only for users; names follow §4): ``queued_moves``,
    ``last_attacked_index`` (-1 initially, None after the phantom: both mean "none"),
    ``collect_area``, ``is_infiltrating``, ``own_general``, ``enemy_general``,
    ``collect_turns_left``.
    """

    def __init__(self, player_index, width, height):
        self.me = int(player_index)
        self.W = W = int(width)
        self.H = H = int(height)
        self.size = size = W * H
        if W <= 0 or H <= 0:
            raise ValueError("width and height must be positive")
        # neighbour tables in the order up, right, down, left (§3)
        raw = []
        on = []
        for i in range(size):
            x, y = i % W, i // W
            raw.append((i - W, i + 1, i + W, i - 1))
            nb = []
            if y > 0:
                nb.append(i - W)
            if x < W - 1:
                nb.append(i + 1)
            if y < H - 1:
                nb.append(i + W)
            if x > 0:
                nb.append(i - 1)
            on.append(tuple(nb))
        self._nbr_raw = raw
        self._nbr = on
        self._nbr_table = np.array([[n if n in nb else -1 for n in r] for r, nb in zip(raw, on)], dtype=np.int64)
        self._edge_w = [min(i // W, H - 1 - i // W) * min(i % W, W - 1 - i % W)
                        for i in range(size)]
        # bot state (§4)
        self.queued_moves = 0
        self.last_attacked_index = -1
        self.collect_area = []
        self.is_infiltrating = False
        self.own_general = -1
        self.enemy_general = -1
        self.collect_turns_left = COLLECT_TURNS  # per instance (A6)
        # per-tick view
        self.turn = 0
        self.armies = [0] * size
        self.terrain = [FOG] * size
        self.cities = set()
        self.own_tiles = []
        self.enemy_tiles = []
        self._walk = [False] * size
        self._search = None  # the tick's arrays for the searches (_arrays)
        self._fogadj = None
        self._out = []

    # ---------------------------------------------------------------- observation
    def observe(self, turn, armies, terrain, cities, generals):
        """Steps 1-3 of §5: load the view, rebuild tile lists, update the generals."""
        size = self.size
        armies = _to_list(armies)
        terrain = _to_list(terrain)
        if len(armies) != size or len(terrain) != size:
            raise ValueError(f"armies/terrain must have length {size}")
        self.turn = int(turn)
        self.armies = armies
        self.terrain = terrain
        cset = set(_to_list(cities))
        self.cities = cset
        me = self.me
        own = [i for i, t in enumerate(terrain) if t == me]
        enemy = [i for i, t in enumerate(terrain) if t >= 0 and t != me]
        walk = [t != -2 and t != -4 for t in terrain]  # owned, empty or fog; not a (fogged) obstacle
        for c in cset:
            if 0 <= c < size:
                walk[c] = False
        self.own_tiles = own
        self.enemy_tiles = enemy
        self._walk = walk
        self._search = None  # the tick's arrays for the searches (_arrays)
        self._fogadj = None
        # generals (step 3)
        self.enemy_general = -1
        for g in _to_list(generals):
            if g is None or g == -1:
                continue
            if self.own_general == -1:
                self.own_general = g
            elif g != self.own_general:
                self.enemy_general = g

    def update(self, turn, armies, terrain, cities, generals):
        """One tick of FloBot (§5). Returns the emitted moves, in order."""
        self.observe(turn, armies, terrain, cities, generals)
        if self.queued_moves > 0:
            self.queued_moves -= 1
        self._out = []
        self._dispatch()
        return self._out

    def _dispatch(self):
        t = self.turn
        if self.enemy_general != -1:
            self.end_game()
        elif self.is_infiltrating:
            self.infiltrate()
        elif t % REINFORCEMENT_INTERVAL == 0 and (
                t // REINFORCEMENT_INTERVAL <= SPREADING_TIMES or not self.enemy_tiles):
            self.spread()
        elif t < REINFORCEMENT_INTERVAL:
            if t <= INITIAL_WAIT_TURNS:
                pass
            elif t == INITIAL_WAIT_TURNS + 1:
                self.discover1()
            elif self.queued_moves == 0:
                self.discover2()
        else:
            self.mid_game()

    # ---------------------------------------------------------------- helpers (§3)
    def emit(self, s, e):
        if e == -1:
            return
        self.queued_moves += 1
        self.last_attacked_index = e
        self._out.append((s, e))

    def _valid_index(self, i):
        return i is not None and 0 <= i < self.size

    def own(self, i):
        return self.terrain[i] == self.me

    def enemy(self, i):
        t = self.terrain[i]
        return t >= 0 and t != self.me

    def walkable(self, n):
        return self._valid_index(n) and self._walk[n]

    def adjacent_to_fog(self, i):
        fa = self._fogadj
        if fa is None:
            fa = self._fogadj = {}
        r = fa.get(i)
        if r is None:
            terrain = self.terrain
            r = False
            for n in self._nbr[i]:
                t = terrain[n]
                if t == -3 or t == -4:
                    r = True
                    break
            fa[i] = r
        return r

    def capture_weight(self, n):
        t = self.terrain[n]
        if t == self.me:
            return 0
        if t == -1 or t == -3:
            return 1
        return 0  # enemy tiles: 0 (Q1)

    def rem(self, s, e):
        """armies[s] - 1 - armies[e], or 0 unless 0 < s, e < size (Q7)."""
        size = self.size
        if s is None or e is None or not (0 < s < size) or not (0 < e < size):
            return 0
        return self.armies[s] - 1 - self.armies[e]

    def edge_weight(self, i):
        return self._edge_w[i]

    def moveable_tiles(self):
        a = self.armies
        return [i for i in self.own_tiles if a[i] > 1]

    def _arrays(self):
        """The tick's view as the numba searches read it (cached until the next observe):
        walk (N,) bool, armies (N,) int64, cost (N,) int64 of entering each tile (§7.3: 1 own
        or fog, 2 empty, 1 + armies an enemy tile), capture (N,) int64 (capture_weight)."""
        if self._search is None:
            terrain, armies = np.array(self.terrain, dtype=np.int64), np.array(self.armies, dtype=np.int64)
            cost = np.where((terrain == self.me) | (terrain == FOG), 1,
                            np.where(terrain == EMPTY, 2, np.where(terrain >= 0, 1 + armies, 1)))
            capture = ((terrain == EMPTY) | (terrain == FOG)).astype(np.int64)
            self._search = np.array(self._walk, dtype=np.bool_), armies, cost, capture
        return self._search

    # ---------------------------------------------------------------- searches (§7)
    def radius_bfs(self, start, radius):
        """§7.1: [(tile, distance)] for distances 1..radius in BFS dequeue order."""
        nbr = self._nbr
        walk = self._walk
        visited = {start}
        q = deque([start])
        layer = 0
        in_layer = 1
        next_layer = 0
        out = []
        while q:
            u = q.popleft()
            if layer != 0:
                out.append((u, layer))
            for n in nbr[u]:
                if n not in visited and walk[n]:
                    visited.add(n)
                    q.append(n)
                    next_layer += 1
            in_layer -= 1
            if in_layer == 0:
                if layer == radius:
                    break
                layer += 1
                in_layer = next_layer
                next_layer = 0
        return out

    def bfs_path(self, start, target):
        """§7.2: the BFS-tree path as moves [(a, b), ...] plus the phantom (None, None);
        [] if the target is not reached."""
        nbr = self._nbr
        walk = self._walk
        parent = {start: None}   # also serves as "done or in the queue"
        q = deque([start])
        found = False
        while q and not found:
            u = q.popleft()
            for n in nbr[u]:
                if n not in parent and walk[n]:
                    parent[n] = u
                    if n == target:
                        found = True
                        break
                    q.append(n)
        if not found:
            return []
        path = [target]
        while parent[path[-1]] is not None:
            path.append(parent[path[-1]])
        path.reverse()
        moves = [(path[i], path[i + 1]) for i in range(len(path) - 1)]
        moves.append((None, None))
        return moves

    def ucs(self, start, ends):
        """§7.3: uniform-cost search from ``start`` to any tile of ``ends``; returns the
        tile path [start, ..., end] or []."""
        size = self.size
        if start is None or not (0 <= start < size) or not ends:
            return []
        is_end = np.zeros(size, dtype=np.bool_)
        is_end[[e for e in ends if e is not None and 0 <= e < size]] = True
        walk, armies, cost, _ = self._arrays()
        return _ucs_kernel(start, is_end, self._nbr_table, walk, cost, armies).tolist()

    def best_values(self, depth):
        """Value table V[s] = best(s, depth).value for every tile s (memoised §6.2)."""
        walk, _, _, capture = self._arrays()
        return _best_values_kernel(depth, self._nbr_table, walk, capture).tolist()

    def best(self, s, d, _V=None):
        """best(s, d) of §6.2: (value, next tile). ``next`` is None when d == 0."""
        if d == 0:
            return 0, None
        V = _V if _V is not None else self.best_values(d - 1)
        best_v, best_n = None, None
        for n in self._nbr[s]:
            if self._walk[n]:
                v = self.capture_weight(n) + V[n]
                if best_v is None or v >= best_v:
                    best_v, best_n = v, n
        v = V[s]
        if best_v is None or v >= best_v:
            best_v, best_n = v, s
        return best_v, best_n

    # ---------------------------------------------------------------- phases (§6)
    def discover1(self):
        og = self.own_general
        if not self._valid_index(og):
            return
        L = self.radius_bfs(og, DISCOVER1_RADIUS)
        if not L:
            return  # Q12
        dmax = L[-1][1]
        target, best_w = None, -1
        for tile, d in reversed(L):
            if d != dmax:
                break
            w = self._edge_w[tile]
            if w > best_w:
                target, best_w = tile, w
        for s, e in self.bfs_path(og, target):
            self.emit(s, e)

    def discover2(self):
        mv = self.moveable_tiles()
        if not mv:
            return
        V = self.best_values(DISCOVER2_DEPTH - 1)
        best_v, best_s, best_n = None, None, None
        for s in mv:
            v, n = self.best(s, DISCOVER2_DEPTH, V)
            if best_v is None or v >= best_v:
                best_v, best_s, best_n = v, s, n
        self.emit(best_s, best_n)

    def spread(self):
        terrain = self.terrain
        cities = self.cities
        entries = []
        for s in self.moveable_tiles():
            c = [n for n in self._nbr[s] if terrain[n] == -1 and n not in cities]
            if c:
                entries.append((s, c))
        entries.sort(key=lambda e: len(e[1]))
        while entries:
            s, c = entries.pop(0)
            if c:
                n = c[0]
                self.emit(s, n)
                for _, cc in entries:
                    if n in cc:
                        cc.remove(n)
                entries.sort(key=lambda e: len(e[1]))

    def get_collect_area(self):
        if self.enemy_tiles:
            armies = self.armies
            target, best_a = None, None
            for i in self.enemy_tiles:
                if self.adjacent_to_fog(i):
                    a = armies[i]
                    if best_a is None or a <= best_a:
                        target, best_a = i, a
            if target is not None:
                return self.ucs(self.own_general, (target,))
        return [self.own_general]

    def collect(self):
        armies = self.armies
        area = set(self.collect_area)
        src, best_a = None, 0
        for i in self.own_tiles:
            a = armies[i]
            if a > 1 and a > best_a and i not in area:
                src, best_a = i, a
        if src is None:
            return
        P = self.ucs(src, area)
        if len(P) > 1:
            self.emit(src, P[1])

    def mid_game(self):
        t = self.turn
        ca = self.collect_area
        if self.enemy_tiles and len(ca) > 1 and \
                (t + ATTACK_TURNS_BEFORE_REINFORCEMENTS + len(ca) - 1) % REINFORCEMENT_INTERVAL == 0:
            self.wave_step()
            return
        self.collect_area = self.get_collect_area()
        if self.queued_moves == 0:
            self.collect()

    def wave_step(self):
        ca = self.collect_area
        if len(ca) == 2:
            self.is_infiltrating = True
        a = ca.pop(0)
        self.emit(a, ca[0])

    def infiltrate(self):
        s = self.last_attacked_index
        if not self._valid_index(s) or self.terrain[s] != self.me:
            self.is_infiltrating = False
            return
        terrain = self.terrain
        armies = self.armies
        me = self.me
        size = self.size
        e, best_a = -1, None
        for n in self._nbr_raw[s]:  # raw indices (Q14); no walkability test (Q6)
            if 0 <= n < size:
                t = terrain[n]
                if t >= 0 and t != me and self.adjacent_to_fog(n):
                    if best_a is None or armies[n] < best_a:
                        e, best_a = n, armies[n]
        if e == -1:
            F = [i for i in self.enemy_tiles if self.adjacent_to_fog(i)]
            P = self.ucs(s, F) if F else []
            e = P[1] if len(P) > 1 else -1
        r = self.rem(s, e)
        if e == -1 or r <= 1:
            self.is_infiltrating = False
        if e != -1 and r >= 1:
            self.emit(s, e)

    def try_to_kill(self):
        G = self.enemy_general
        armies = self.armies
        terrain = self.terrain
        me = self.me
        aG = armies[G]
        A = []
        for n in self._nbr[G]:
            if terrain[n] == me:
                if armies[n] - 1 > aG + 1:  # Q2: the odd-tick margin always applies
                    self.emit(n, G)
                    self.is_infiltrating = False
                    return True
                if armies[n] > 1:
                    A.append(n)
        if len(A) >= 2 and sum(armies[n] - 1 for n in A) > aG:
            s, best_a = None, None
            for n in A:
                if best_a is None or armies[n] > best_a:
                    s, best_a = n, armies[n]
            self.emit(s, G)
            return True
        return False

    def march(self, s):
        P = self.ucs(s, (self.enemy_general,))
        if len(P) > 2:
            self.emit(s, P[1])
        else:
            self.collect_turns_left = COLLECT_TURNS

    def end_game(self):
        G = self.enemy_general
        if not self.is_infiltrating:
            if self.try_to_kill():
                return
            if self.collect_turns_left > 0:
                P = self.ucs(self.own_general, (G,))
                if P:
                    P = P[:-1]
                self.collect_area = P
                self.collect()
                self.collect_turns_left -= 1
            elif self.collect_turns_left == 0:
                self.march(self.own_general)
                self.collect_turns_left = -1  # overwrites march's reset (Q8)
            else:
                self.march(self.last_attacked_index)
        else:
            if self.try_to_kill():
                return
            P = self.ucs(self.last_attacked_index, (G,))
            if len(P) <= 2 or self.rem(P[0], P[1]) <= 1:
                self.is_infiltrating = False
            if len(P) > 2:
                self.emit(P[0], P[1])


# --------------------------------------------------------------------------------------
# agents for generals_env
# --------------------------------------------------------------------------------------
class ScriptedAgent(generals_env.Agent):
    """The scripted agents: ``generals_env.Agent`` (one seat set per game, ``act(env, obs, action_mask,
    active)`` -> (n_envs, k) actions, ``place``, ``reset``) reading the game state from ``env``;
    ``obs`` and ``action_mask`` are optional where an agent does not need them."""

    def act(self, env, obs=None, action_mask=None, active=None):  # pragma: no cover
        raise NotImplementedError


class IdleAgent(ScriptedAgent):
    """Always passes."""

    def act(self, env, obs=None, action_mask=None, active=None):
        return np.full((self.n_envs, self.k), generals_env.pass_action(env.height, env.width),
                       dtype=np.int64)


class RandomAgent(ScriptedAgent):
    """A uniformly random legal *move* (full or half) from ``action_mask``; it passes only
    when no move is legal. Seeded by ``seed`` (numpy Generator).

    ``action_mask`` is ``info["action_mask"]`` of the last reset/step, shape
    ``(n_envs, n_players, n_actions)``; required."""

    def __init__(self, n_envs, seats, seed=None):
        super().__init__(n_envs, seats)
        self.rng = np.random.default_rng(seed)

    def act(self, env, obs=None, action_mask=None, active=None):
        if action_mask is None:
            raise ValueError("RandomAgent.act needs action_mask (info['action_mask'])")
        mask = np.asarray(action_mask)
        sub = mask[np.arange(self.n_envs)[:, None], self.seat_array]  # (n_envs, k, n_actions)
        n_act = sub.shape[-1]
        moves = sub[..., :n_act - 1]
        r = self.rng.random(moves.shape)
        r[~moves] = -1.0
        a = r.argmax(-1)
        none = ~moves.any(-1)
        a[none] = n_act - 1  # pass
        if active is not None:
            a[~np.asarray(active, bool)] = n_act - 1
        return a.astype(np.int64)


class FloBotAgent(ScriptedAgent):
    """FloBot players in batched ``generals_env.GeneralsEnv`` games.

    One ``FloBot`` per (game slot, controlled seat).  Each ``act(env)`` call, for each of
    its games and seats:

    1. new game detection: if ``env.tick[e] == 0`` or the tick did not increase since the
       previous call, a fresh ``FloBot`` (and an empty server queue) replaces the old one.
       ``reset(env_indices)`` does the same explicitly (use it after ``set_state``).
    2. if ``tick >= 1`` (spec A5) and the player's own general is still visible (i.e. it is
       alive), ``update`` runs on ``env.api_view(e, seat)``, the view of ``S_tick`` (from one
       batched ``env.api_views`` call per seat column), and
       its emitted moves are appended to the seat's FIFO queue (``agent.queues[e][j]``).
    3. like the server (rules §4.4), queued moves are popped until one is valid on the
       current board (own start tile, army >= 2, orthogonal on-board neighbour, not a
       mountain); that one becomes this tick's engine action (a full move, half = 0).  If
       the queue runs empty the action is a pass.

    The returned array is the action FloBot actually executes this tick, pass included;
    ``agent.last_actions`` keeps a copy and ``agent.last_emitted[e][j]`` the raw emitted
    moves of this call (for demonstrations).

    Limitation: validity is checked on the board at the start of the tick.  In Mode A a
    move that is valid then can still be invalidated by an opponent move that runs earlier
    in the same tick; the engine then skips it (one action per player and tick), whereas
    the real server would try the next queued move in the same tick.
    """

    def __init__(self, n_envs, seats):
        super().__init__(n_envs, seats)
        self.bots = [[None] * self.k for _ in range(self.n_envs)]
        self.queues = [[deque() for _ in range(self.k)] for _ in range(self.n_envs)]
        self.last_tick = [-1] * self.n_envs
        self.update_time = 0.0   # seconds spent inside FloBot.update (for benchmarks)
        self.n_updates = 0
        self.last_actions = None
        self.last_emitted = [[[] for _ in range(self.k)] for _ in range(self.n_envs)]

    def reset(self, env_indices=None):
        idx = range(self.n_envs) if env_indices is None else env_indices
        for e in idx:
            e = int(e)
            self.bots[e] = [None] * self.k
            self.queues[e] = [deque() for _ in range(self.k)]
            self.last_tick[e] = -1

    def act(self, env, obs=None, action_mask=None, active=None):
        H, W = int(env.height), int(env.width)
        perf = time.perf_counter
        pass_a = generals_env.pass_action(H, W)
        out = np.full((self.n_envs, self.k), pass_a, dtype=np.int64)
        ticks = np.asarray(env.tick)
        views = [None] * self.k  # per seat column, every game's bot-API view in one kernel call, when needed
        for e in range(self.n_envs):
            if active is not None and not active[e]:
                self.last_emitted[e] = [[] for _ in range(self.k)]
                continue
            t = int(ticks[e])
            if t == 0 or t <= self.last_tick[e]:
                self.reset([e])
            self.last_tick[e] = t
            owner = kind = army = None
            for j, p in enumerate(self.seats[e]):
                self.last_emitted[e][j] = []
                bot = self.bots[e][j]
                if bot is None:
                    bot = self.bots[e][j] = FloBot(p, W, H)
                q = self.queues[e][j]
                if t >= 1:
                    if views[j] is None:
                        views[j] = env.api_views(self.seat_array[:, j])
                    v = views[j]
                    if v["generals"][e, p] != -1:
                        t0 = perf()
                        em = bot.update(t, v["armies"][e].tolist(), v["terrain"][e].tolist(),
                                        np.flatnonzero(v["city"][e]).tolist(), v["generals"][e].tolist())
                        self.update_time += perf() - t0
                        self.n_updates += 1
                        self.last_emitted[e][j] = em
                        q.extend(em)
                if not q:
                    continue
                if owner is None:
                    owner = env.owner[e].reshape(-1)
                    kind = env.kind[e].reshape(-1)
                    army = env.army[e].reshape(-1)
                action = generals_env.pop_valid_move(q, p, owner, kind, army, H, W)[0]
                if action is not None:
                    out[e, j] = action
        self.last_actions = out.copy()
        return out


# --------------------------------------------------------------------------------------
# benchmark and CLI (games against opponents: python evaluate.py match flobot OPPONENT)
# --------------------------------------------------------------------------------------
def bench(seconds=3.0, presets=(None, "1v1"), seed=0, n_envs=8):
    """Time ``FloBot.update`` in FloBot-vs-FloBot games (``n_envs`` games in parallel, new
    games as old ones end, for about ``seconds`` per preset).  Only the time spent inside
    ``update`` is counted (not the engine, ``api_view`` or the queue handling).
    Returns ``{name: (updates_per_s, n_updates, height, width)}``."""
    out = {}
    for preset in presets:
        env = generals_env.GeneralsEnv(n_envs, seed=seed, **({} if preset is None else dict(preset=preset)))
        env.reset(seed=seed)
        agent = FloBotAgent(n_envs, [0, 1])
        t_end = time.perf_counter() + seconds
        while time.perf_counter() < t_end:
            full = np.zeros((n_envs, env.n_players), dtype=np.int64)
            agent.place(agent.act(env), full)
            env.step(full)  # autoreset: the agent sees tick 0 and starts fresh bots
        t_upd, n_upd = agent.update_time, agent.n_updates
        out[preset or "12x12"] = (n_upd / t_upd if t_upd > 0 else float("nan"), n_upd,
                                  int(env.height), int(env.width))
    return out


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "bench":
        p = argparse.ArgumentParser(prog="flobot.py bench",
                                    description="FloBot updates per second")
        p.add_argument("--seconds", type=float, default=3.0)
        p.add_argument("--seed", type=int, default=0)
        a = p.parse_args(argv[1:])
        if a.seconds <= 0:
            p.error("--seconds must be positive")
        for name, (ups, n, H, W) in bench(a.seconds, seed=a.seed).items():
            print(f"{name:6s} ({H}x{W}): {ups:8.0f} FloBot updates/s (1 core, {n} updates timed)")
        return 0
    print("usage: python flobot.py bench [--seconds S] [--seed N]   (FloBot updates per second)\n"
          "to play FloBot: python evaluate.py match flobot {random,idle,flobot,CHECKPOINT} --games N "
          "[--preset 1v1] [--gif PATH]")
    return 0 if argv in (["-h"], ["--help"]) else 2


if __name__ == "__main__":
    sys.exit(main())
