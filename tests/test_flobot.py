"""Tests of the FloBot port (flobot.py) against docs/flobot_spec.md.

Unit tests drive ``FloBot`` on small hand-built bot-API views; regression targets R1-R6
and the strength tests play in ``generals_env``."""
import copy
import heapq
import itertools
import sys
from collections import deque
from pathlib import Path

import numpy as np
import pytest

import evaluate
import flobot
from flobot import FloBot, FloBotAgent, IdleAgent, RandomAgent

ge = pytest.importorskip("generals_env")


# ------------------------------------------------------------------------------------
# hand-built bot-API views
# ------------------------------------------------------------------------------------
def view(rows, n_players=2):
    """Parse an ASCII board: one string per row, tokens separated by spaces.

    ``.`` empty, ``#`` mountain, ``?`` fog, ``%`` fog obstacle, ``c<n>`` visible neutral
    city with n armies, ``A<n>``/``B<n>``/... a tile of player 0/1/... with n armies,
    suffix ``g`` its general, suffix ``k`` a city it owns."""
    grid = [r.split() for r in rows]
    H, W = len(grid), len(grid[0])
    assert all(len(r) == W for r in grid)
    armies, terrain, cities = [], [], []
    generals = [-1] * n_players
    for y, row in enumerate(grid):
        for x, tok in enumerate(row):
            i = y * W + x
            if tok in (".", "#", "?", "%"):
                terrain.append({".": -1, "#": -2, "?": -3, "%": -4}[tok])
                armies.append(0)
            elif tok[0] == "c":
                terrain.append(-1)
                armies.append(int(tok[1:]))
                cities.append(i)
            else:
                p = ord(tok[0]) - ord("A")
                suffix = tok[-1] if tok[-1] in "gk" else ""
                n = int(tok[1:len(tok) - len(suffix)])
                terrain.append(p)
                armies.append(n)
                if suffix == "g":
                    generals[p] = i
                elif suffix == "k":
                    cities.append(i)
    return dict(W=W, H=H, armies=armies, terrain=terrain, cities=cities, generals=generals)


def make_bot(rows, me=0, turn=60):
    v = view(rows)
    bot = FloBot(me, v["W"], v["H"])
    bot.observe(turn, v["armies"], v["terrain"], v["cities"], v["generals"])
    bot._out = []
    return bot, v


def upd(bot, v, turn):
    return bot.update(turn, v["armies"], v["terrain"], v["cities"], v["generals"])


# ------------------------------------------------------------------------------------
# helpers and searches
# ------------------------------------------------------------------------------------
def test_rem_index_zero_quirk():
    bot, _ = make_bot(["A9 A5 B2", "A7 . ."])
    assert bot.rem(1, 2) == 5 - 1 - 2
    assert bot.rem(0, 1) == 0      # Q7: start index 0
    assert bot.rem(3, 0) == 0      # Q7: end index 0
    assert bot.rem(1, -1) == 0 and bot.rem(1, 6) == 0 and bot.rem(None, 1) == 0
    assert bot.rem(3, 1) == 7 - 1 - 5  # own target armies are subtracted too


def test_walkable_and_fog_adjacency():
    bot, _ = make_bot(["A5g c40 # ?", "B3 . % A2k"])
    assert [bot.walkable(i) for i in range(8)] == \
        [True, False, False, True, True, True, False, False]
    assert not bot.walkable(-1) and not bot.walkable(8)
    assert bot.adjacent_to_fog(2) and bot.adjacent_to_fog(5) and not bot.adjacent_to_fog(0)


class Heap:
    """flobot's numba heap over tiles 0..len(g)-1, priorities g (then more armies first)."""

    def __init__(self, g, armies=None):
        self.g = np.asarray(g, dtype=np.int64)
        self.armies = np.zeros(len(g), dtype=np.int64) if armies is None else np.asarray(armies, dtype=np.int64)
        self.heap, self.n = np.zeros(len(g) + 2, dtype=np.int64), 0

    def push(self, x):
        self.n = flobot.heap_push(self.heap, self.n, self.g, self.armies, x)

    def pop(self):
        if self.n == 0:
            return None
        top, self.n = flobot.heap_pop(self.heap, self.n, self.g, self.armies)
        return int(top)

    def items(self):
        return self.heap[1:self.n + 1].tolist()


def test_heap_exact_behaviour_and_difference_from_heapq():
    # code42day-binary-heap: after popping a, the last item (c) moves to the root and
    # stays there on equal keys, so equal items come out a, c, b (heapq FIFO: a, b, c)
    a, b, c = 0, 1, 2
    h = Heap([0, 0, 0])
    for x in (a, b, c):
        h.push(x)
    assert h.items() == [a, b, c]
    assert [h.pop(), h.pop(), h.pop(), h.pop()] == [a, c, b, None]
    q, count = [], itertools.count()
    for x in (a, b, c):
        heapq.heappush(q, (0, next(count), x))
    assert [heapq.heappop(q)[2] for _ in range(3)] == [a, b, c]
    # strict order on distinct keys; exact slot layout after pushes and a pop
    p, q_, r, s_, t = range(5)
    h = Heap([5, 3, 4, 1, 3])
    for x in (p, q_, r, s_, t):
        h.push(x)
    assert h.items() == [s_, q_, r, p, t]
    assert h.pop() == s_
    assert h.items() == [t, q_, r, p]   # t replaces the root; q is not before t
    assert [h.pop() for _ in range(4)] == [t, q_, r, p]  # heapq: q before t
    # equal cost: more armies first
    h = Heap([2, 2, 2], armies=[1, 7, 3])
    for x in range(3):
        h.push(x)
    assert [h.pop() for _ in range(3)] == [1, 2, 0]


def test_ucs_tie_order_follows_ported_heap():
    # S=4 pushes up(1), right(5), down(7) with equal g and armies; the ported heap pops
    # 1, then 7 (moved to the root), then 5, so the goal 8 gets parent 7.  A FIFO heapq
    # would pop 5 first and give [4, 5, 8].
    bot, _ = make_bot(["# A1 #", "# A5 A1", "# A1 A1"])
    assert bot.ucs(4, [8]) == [4, 7, 8]


def test_ucs_costs_and_army_tiebreak():
    # fog (cost 1) beats visible empty (cost 2) on routes of equal length
    bot, _ = make_bot(["A5 . .", "? # .", "? ? A1"])
    assert bot.ucs(0, [8]) == [0, 3, 6, 7, 8]
    # equal g: the tile with more armies is popped first and becomes the parent
    bot, _ = make_bot(["A2g A2", "A5 A1"])
    assert bot.ucs(0, [3]) == [0, 2, 3]
    bot, _ = make_bot(["A2g A5", "A2 A1"])
    assert bot.ucs(0, [3]) == [0, 1, 3]
    # enemy tiles cost 1 + armies: a detour round a strong enemy tile
    bot, _ = make_bot(["A2g B9 A1", "A1 . A1"])
    assert bot.ucs(0, [2]) == [0, 3, 4, 5, 2]
    # goal at the start, unreachable goal, no goal, invalid start
    assert bot.ucs(0, [0]) == [0]
    bot, _ = make_bot(["A2g # A1"])
    assert bot.ucs(0, [2]) == [] and bot.ucs(0, []) == []
    assert bot.ucs(-1, [0]) == [] and bot.ucs(None, [0]) == []


def _random_view(rng, H, W):
    terrain = rng.choice([-1, -1, -2, -3, -3, -4, 0, 0, 1], size=H * W).tolist()
    armies = [int(rng.integers(0, 9)) if t >= -1 else 0 for t in terrain]
    cities = [i for i, t in enumerate(terrain) if t >= -1 and rng.random() < 0.1]
    return dict(W=W, H=H, armies=armies, terrain=terrain, cities=cities, generals=[-1, -1])


def test_best_memo_equals_exhaustive_recursion():
    rng = np.random.default_rng(0)
    for _ in range(6):
        v = _random_view(rng, 4, 5)
        bot = FloBot(0, 5, 4)
        bot.observe(40, v["armies"], v["terrain"], v["cities"], v["generals"])

        def naive(s, d):  # the original's exhaustive search, options in its order
            if d == 0:
                return 0, None
            opts = [(bot.capture_weight(n) + naive(n, d - 1)[0], n)
                    for n in bot._nbr[s] if bot.walkable(n)]
            opts.append((naive(s, d - 1)[0], s))
            best = opts[0]
            for o in opts:
                if o[0] >= best[0]:
                    best = o
            return best

        for s in range(20):
            for d in (1, 3, 5):
                assert bot.best(s, d) == naive(s, d), (s, d)


def _ucs_reference(bot, start, ends):
    """§7.3 in plain Python on a list heap with the same sift rules (FloBot's search before it
    moved to numba): g, then more armies first; the heap rebuilt on a cheaper path."""
    def before(a, b):
        return g[a] < g[b] or (g[a] == g[b] and armies[a] > armies[b])

    def sift_down(k):
        while True:
            m, left = k, 2 * k
            for child in (left, left + 1):
                if child < len(heap) and before(heap[child], heap[m]):
                    m = child
            if m == k:
                return
            heap[k], heap[m] = heap[m], heap[k]
            k = m
    if start is None or not 0 <= start < bot.size or not ends:
        return []
    cost, armies = bot._arrays()[2].tolist(), bot.armies
    g, parent, seen, closed, heap = {start: 0}, {}, set(), set(), [None, start]
    while len(heap) > 1:
        u, last = heap[1], heap.pop()
        if len(heap) > 1:
            heap[1] = last
            sift_down(1)
        if u in ends:
            path = [u]
            while path[-1] != start:
                path.append(parent[path[-1]])
            return path[::-1]
        closed.add(u)
        for n in bot._nbr[u]:
            if n in closed or not bot.walkable(n):
                continue
            g2 = g[u] + cost[n]
            if n not in seen:
                seen.add(n)
                parent[n], g[n] = u, g2
                heap.append(n)
                k = len(heap) - 1
                while k > 1 and before(n, heap[k >> 1]):
                    heap[k], heap[k >> 1] = heap[k >> 1], n
                    k >>= 1
            elif g2 < g[n]:
                parent[n], g[n] = u, g2
                for k in range((len(heap)) // 2, 0, -1):
                    sift_down(k)
    return []


def test_ucs_equals_the_plain_python_search_on_random_views():
    rng = np.random.default_rng(2)
    checked = 0
    for _ in range(60):
        H, W = (int(x) for x in rng.integers(2, 9, 2))
        v = _random_view(rng, H, W)
        v["armies"] = [a * int(rng.integers(1, 40)) for a in v["armies"]]  # large armies too
        bot = FloBot(int(rng.integers(0, 2)), W, H)
        bot.observe(60, v["armies"], v["terrain"], v["cities"], v["generals"])
        for _ in range(8):
            start = int(rng.integers(0, H * W))
            ends = set(rng.integers(0, H * W, int(rng.integers(1, 4))).tolist())
            path = bot.ucs(start, ends)
            assert path == _ucs_reference(bot, start, ends)
            checked += bool(path)
    assert checked > 100  # most searches find a path


def test_ucs_cost_is_optimal():
    rng = np.random.default_rng(1)
    for _ in range(20):
        v = _random_view(rng, 6, 6)
        bot = FloBot(0, 6, 6)
        bot.observe(60, v["armies"], v["terrain"], v["cities"], v["generals"])
        cost = bot._arrays()[2]
        start, goal = (int(x) for x in rng.integers(0, 36, 2))
        # reference Dijkstra on entry costs
        dist = {start: 0}
        todo = [(0, start)]
        while todo:
            d, u = heapq.heappop(todo)
            if d > dist[u]:
                continue
            for n in bot._nbr[u]:
                if bot.walkable(n) and d + cost[n] < dist.get(n, 1 << 60):
                    dist[n] = d + cost[n]
                    heapq.heappush(todo, (dist[n], n))
        path = bot.ucs(start, [goal])
        if goal not in dist:
            assert path == []
            continue
        assert path[0] == start and path[-1] == goal
        assert all(b in bot._nbr[a] and bot.walkable(b) for a, b in zip(path, path[1:]))
        assert sum(cost[n] for n in path[1:]) == dist[goal]


# ------------------------------------------------------------------------------------
# DISCOVER-1 (tick 24)
# ------------------------------------------------------------------------------------
def test_discover1_small_open_board():
    # 5x5 open board, general at the centre: farthest tiles are the corners (edgeWeight 0)
    # and the latest of them in BFS order is 20 (bottom-left)
    rows = [" ".join(["."] * 5)] * 5
    rows[2] = ". . A13g . ."
    bot, v = make_bot(rows, turn=24)
    out = upd(bot, v, 24)
    assert out == [(12, 17), (17, 22), (22, 21), (21, 20), (None, None)]
    assert bot.queued_moves == 5 and bot.last_attacked_index is None


def _reference_bfs_order(v, start):
    W, H = v["W"], v["H"]
    walk = [t not in (-2, -4) for t in v["terrain"]]
    for c in v["cities"]:
        walk[c] = False
    dist = {start: 0}
    q = deque([start])
    order = []
    while q:
        u = q.popleft()
        order.append(u)
        x, y = u % W, u // W
        for n, ok in ((u - W, y > 0), (u + 1, x < W - 1), (u + W, y < H - 1), (u - 1, x > 0)):
            if ok and walk[n] and n not in dist:
                dist[n] = dist[u] + 1
                q.append(n)
    return order, dist


def test_discover1_equal_edge_weight_latest_in_bfs_order():
    # 9x9 with a mountain ring: the four interior corners are farthest (6) with edgeWeight 1
    rows = []
    for y in range(9):
        rows.append(" ".join("#" if y in (0, 8) or x in (0, 8) else "." for x in range(9)))
    rows[4] = "# . . . A13g . . . #"
    bot, v = make_bot(rows, turn=24)
    order, dist = _reference_bfs_order(v, 40)
    far = [u for u in order if dist[u] == 6]
    assert sorted(far) == [10, 16, 64, 70] and {bot.edge_weight(u) for u in far} == {1}
    out = upd(bot, v, 24)
    assert out[-1] == (None, None) and len(out) == 7
    assert out[-2][1] == far[-1]          # the latest in BFS order
    # open one ring tile: it becomes the only farthest tile and wins with edgeWeight 0
    rows[0] = "# . # # # # # # #"
    bot, v = make_bot(rows, turn=24)
    out = upd(bot, v, 24)
    assert bot.edge_weight(1) == 0 and out[-2][1] == 1 and len(out) == 8


def test_discover1_prefers_larger_edge_weight_and_empty_bfs_is_noop():
    # 1-row corridor and a 2x2 pocket at equal distance: the pocket tile with weight > 0 wins
    bot, v = make_bot(["# # # # #", "# A13g . . #", "# . # . #", "# # # # #"], turn=24)
    # farthest from 6: 13 (distance 3, weight 1*min(3,1)=1) ... check against a reference
    order, dist = _reference_bfs_order(v, 6)
    dmax = max(dist.values())
    far = [u for u in order if dist[u] == dmax]
    best = max(far, key=lambda u: (bot.edge_weight(u), order.index(u)))
    out = upd(bot, v, 24)
    assert out[-2][1] == best
    # Q12: walled-in general: nothing emitted, no crash
    bot, v = make_bot(["# # #", "# A13g #", "# # #"], turn=24)
    assert upd(bot, v, 24) == [] and bot.queued_moves == 0


# ------------------------------------------------------------------------------------
# DISCOVER-2
# ------------------------------------------------------------------------------------
def test_discover2_only_own_or_enemy_waits_with_self_move():
    bot, v = make_bot(["# # # # #", "# A5g B1 A2 #", "# # # # #"], turn=40)
    assert bot.best(6, 6) == (0, 6) and bot.best(8, 6) == (0, 8)
    out = upd(bot, v, 40)
    assert out == [(8, 8)]                      # higher index; wait wins the tie (Q4)
    assert bot.queued_moves == 1 and bot.last_attacked_index == 8


def test_discover2_enemy_weight_zero():
    # walled stack whose only exit is an enemy tile bordering open fog: root value 5 (not 8)
    bot, v = make_bot(["# # # # # # # #", "# A5g B1 ? ? ? ? #", "# # # # # # # #"], turn=40)
    assert bot.best(9, 6) == (5, 10)
    assert upd(bot, v, 40) == [(9, 10)]


def test_discover2_ties_higher_start_and_later_option():
    # two stacks on open fog: both root value 6; higher index wins; at the root every
    # step scores 6 and "left" is the latest of them (wait scores 5)
    bot, v = make_bot(["? ? ? ? ? ?", "? A2g ? ? A2 ?", "? ? ? ? ? ?"], turn=40)
    assert bot.best(7, 6)[0] == 6 and bot.best(10, 6) == (6, 9)
    assert upd(bot, v, 40) == [(10, 9)]
    # with only down and up open, down (the later) wins
    bot, v = make_bot(["# ? #", "# A2g #", "# ? #", "# ? #"], turn=40)
    assert upd(bot, v, 40) == [(4, 7)]


def test_discover2_gated_by_queued_moves():
    bot, v = make_bot(["? ? ?", "? A5g ?", "? ? ?"], turn=30)
    bot.queued_moves = 2
    assert upd(bot, v, 30) == [] and bot.queued_moves == 1
    assert len(upd(bot, v, 31)) == 1


# ------------------------------------------------------------------------------------
# SPREAD and the dispatcher
# ------------------------------------------------------------------------------------
def test_spread_fewest_candidates_first():
    # stack 0 has candidates [1, 3], stack 2 only [1]; stack 2 takes 1, stack 0 then takes 3
    bot, v = make_bot(["A2g . A2", ". # #"], turn=50)
    assert upd(bot, v, 50) == [(2, 1), (0, 3)]
    assert bot.queued_moves == 2


def test_spread_candidates_visible_empty_non_city_only():
    bot, v = make_bot(["? A2 c40", "B1 A3g .", "% A1 ."], turn=100)
    # tile 1: fog/city excluded -> none; general 4: up own, right 5 '.', down own, left enemy
    assert upd(bot, v, 100) == [(4, 5)]


def test_dispatcher_spread_ticks():
    rows = ["A5g . . ?", ". . B1 ?"]
    for t, spread in ((50, True), (150, True), (200, True), (250, False)):
        bot, v = make_bot(rows, turn=t)
        out = upd(bot, v, t)
        assert (out == [(0, 1)]) == spread, t
    # no enemy tile in view: spread on every multiple of 50
    bot, v = make_bot(["A5g . . ?", ". . . ?"], turn=250)
    assert upd(bot, v, 250) == [(0, 1)]
    # early game: idle through 23
    bot, v = make_bot(["A5g . ?"], turn=1)
    assert all(upd(bot, v, t) == [] for t in range(1, 24))


# ------------------------------------------------------------------------------------
# collect area, COLLECT, WAVE
# ------------------------------------------------------------------------------------
def test_collect_source_lowest_index_on_ties():
    bot, v = make_bot(["A5 . A9g . A5"], turn=60)
    assert upd(bot, v, 60) == [(0, 1)]
    assert bot.collect_area == [2]


def test_collect_source_excludes_area_and_needs_two_armies():
    bot, v = make_bot(["A1 . A9g . A1"], turn=60)
    assert upd(bot, v, 60) == []
    bot, v = make_bot(["A3 . A9g . A4"], turn=60)
    assert upd(bot, v, 60) == [(4, 3)]
    bot.queued_moves = 3                         # COLLECT waits for the queue
    assert upd(bot, v, 61) == [] and bot.collect_area == [2]


def test_collect_target_lowest_army_highest_index():
    bot, _ = make_bot(["A9g . . B2 ?", ". . . B2 ?"], turn=60)
    area = bot.get_collect_area()
    assert area[0] == 0 and area[-1] == 8
    bot, _ = make_bot(["A9g . . B1 ?", ". . . B2 ?"], turn=60)
    assert bot.get_collect_area()[-1] == 3
    # enemy tiles not next to fog: gather at the general
    bot, _ = make_bot(["A9g . . B2", ". . . B2"], turn=60)
    assert bot.get_collect_area() == [0]
    # unreachable target: [] (Q13), and COLLECT then idles
    bot, v = make_bot(["A9g A5 # B2 ?"], turn=60)
    assert upd(bot, v, 60) == [] and bot.collect_area == []


def test_wave_timing_and_infiltrate_flag():
    # collectArea of length L = 4 (general ... target): steps on t = 41 - L (mod 50),
    # i.e. 87, 88, 89; the area is frozen during the wave and recomputed otherwise
    bot, v = make_bot(["A20g A1 A1 B1 ?"], turn=80)
    outs = {t: upd(bot, v, t) for t in range(80, 90)}
    assert {t: o for t, o in outs.items() if o} == {87: [(0, 1)], 88: [(1, 2)], 89: [(2, 3)]}
    assert bot.is_infiltrating is True and bot.collect_area == [3]
    # tick 90: INFILTRATE; on this static map tile 3 is still the enemy's, so it stops
    assert upd(bot, v, 90) == [] and bot.is_infiltrating is False
    # wave steps run whatever queuedMoves says (Q11)
    bot, v = make_bot(["A20g A1 A1 B1 ?"], turn=86)
    upd(bot, v, 86)
    bot.queued_moves = 5
    assert upd(bot, v, 87) == [(0, 1)] and bot.queued_moves == 5


# ------------------------------------------------------------------------------------
# INFILTRATE
# ------------------------------------------------------------------------------------
def test_infiltrate_weakest_neighbour_and_stop_rules():
    rows = ["? ? ? ?", "? B3 ? ?", "B2 A6 B2 ?", "? ? ? ?"]
    bot, v = make_bot(rows, turn=91)
    bot.is_infiltrating, bot.last_attacked_index = True, 9
    # candidates (all next to fog): up 5 (3), right 10 (2), left 8 (2): right, the first 2
    assert upd(bot, v, 91) == [(9, 10)] and bot.is_infiltrating   # rem = 3 > 1
    bot, v = make_bot(["? ? ?", "B4 A6 ?", "? ? ?"], turn=91)
    bot.is_infiltrating, bot.last_attacked_index = True, 4
    assert upd(bot, v, 91) == [(4, 3)] and not bot.is_infiltrating  # rem = 1: move, stop
    bot, v = make_bot(["? ? ?", "B5 A6 ?", "? ? ?"], turn=91)
    bot.is_infiltrating, bot.last_attacked_index = True, 4
    assert upd(bot, v, 91) == [] and not bot.is_infiltrating        # rem = 0
    # lastAttackedIndex not own / none: stop at once
    for lai in (3, -1, None):
        bot, v = make_bot(["? ? ?", "B1 A6 ?", "? ? ?"], turn=91)
        bot.is_infiltrating, bot.last_attacked_index = True, lai
        assert upd(bot, v, 91) == [] and not bot.is_infiltrating


def test_infiltrate_ucs_fallback():
    bot, v = make_bot(["A9 A1 . B1 ?", "? ? ? ? ?"], turn=91)
    bot.is_infiltrating, bot.last_attacked_index = True, 1
    # no enemy neighbour next to fog: one ucs step toward the fog-adjacent enemy tiles
    assert upd(bot, v, 91) == []            # rem(1, 2) = 1-1-0 = 0 -> stop, no move
    bot, v = make_bot(["A1 A9 . B1 ?", "? ? ? ? ?"], turn=91)
    bot.is_infiltrating, bot.last_attacked_index = True, 1
    assert upd(bot, v, 91) == [(1, 2)] and bot.is_infiltrating


def test_infiltrate_q14_row_wrap():
    # the stack at column 0 (tile 8) "sees" tile 7, the last tile of the row above, as
    # its left neighbour; 7 is an enemy tile next to fog, so the non-adjacent move is sent
    rows = ["? . A2 .", ". . . B1", "A5 . ? ?", ". . ? ?"]
    bot, v = make_bot(rows, turn=91)
    bot.is_infiltrating, bot.last_attacked_index = True, 8
    assert upd(bot, v, 91) == [(8, 7)]
    assert bot.last_attacked_index == 7 and bot.queued_moves == 1 and bot.is_infiltrating
    assert upd(bot, v, 92) == [] and not bot.is_infiltrating   # 7 is not own: stop


# ------------------------------------------------------------------------------------
# END GAME
# ------------------------------------------------------------------------------------
def test_kill_threshold_plus_three():
    bot, v = make_bot(["A1g . . ? ?", ". . A7 B4g ?"], turn=121)
    assert bot.enemy_general == 8
    assert upd(bot, v, 121) == [(7, 8)]
    bot, v = make_bot(["A1g . . ? ?", ". . A6 B4g ?"], turn=121)
    bot.is_infiltrating = True
    bot._out = []
    assert bot.try_to_kill() is False and bot._out == []


def test_group_attack():
    rows = ["A1g ? A3 ?", "? A4 B4g ?"]
    bot, v = make_bot(rows, turn=121)
    bot.is_infiltrating = True
    bot._out = []
    assert bot.try_to_kill() is True
    assert bot._out == [(5, 6)] and bot.is_infiltrating is True
    # sum (2 + 2) = 4 is not > 4: no group attack; equal armies: first in neighbour order
    bot, _ = make_bot(["A1g ? A3 ?", "? A3 B4g ?"], turn=121)
    assert bot.try_to_kill() is False
    bot, _ = make_bot(["A1g ? A4 ?", "? A4 B4g ?"], turn=121)
    assert bot.try_to_kill() is True and bot._out == [(2, 6)]


def test_rush_gathers_then_marches():
    rows = ["A2g A1 A1 . . B9g", "A6 ? ? ? ? ?"]
    bot, v = make_bot(rows, turn=121)
    out = upd(bot, v, 121)
    # gather: collectArea = ucs(general, [G]) minus G; the 6-stack steps onto it
    assert bot.collect_area == [0, 1, 2, 3, 4] and out == [(6, 0)]
    assert bot.collect_turns_left == 19
    bot.collect_turns_left = 0
    out = upd(bot, v, 122)
    assert out == [(0, 1)] and bot.collect_turns_left == -1     # Q8 overwrite
    out = upd(bot, v, 123)
    assert out == [(1, 2)]                                      # march from lastAttacked
    bot.last_attacked_index = 4                                 # next to G: gather again
    assert upd(bot, v, 124) == [] and bot.collect_turns_left == 20


def test_endgame_while_infiltrating():
    rows = ["A1g . . . ? ?", "? A9 A1 . B5g ?"]
    bot, v = make_bot(rows, turn=121)
    bot.is_infiltrating, bot.last_attacked_index = True, 7
    out = upd(bot, v, 121)
    assert out == [(7, 8)] and bot.is_infiltrating           # rem(7, 8) = 9-1-1 = 7
    bot.last_attacked_index = 9
    assert upd(bot, v, 122) == [] and not bot.is_infiltrating  # next to G: len(P) == 2


# ------------------------------------------------------------------------------------
# the engine: agents, regression targets R1-R6, fog, strength
# ------------------------------------------------------------------------------------
def _blank(H, W):
    kind = np.zeros((1, H, W), np.int8)
    owner = np.full((1, H, W), -1, np.int8)
    army = np.zeros((1, H, W), np.int32)
    return kind, owner, army


def _put(kind, owner, army, y, x, p, a, k=ge.PLAIN):
    kind[0, y, x], owner[0, y, x], army[0, y, x] = k, p, a


def _run(env, ticks, agent, opponent):
    """Step ``ticks`` times; returns {tick: (emitted, executed action, bot state)}."""
    rec = {}
    for _ in range(ticks):
        full = np.zeros((env.n_envs, env.n_players), np.int64)
        agent.place(agent.act(env), full)
        opponent.place(opponent.act(env), full)
        t = int(env.tick[0])
        b = agent.bots[0][0]
        rec[t] = (list(agent.last_emitted[0][0]), int(agent.last_actions[0, 0]),
                  dict(q=b.queued_moves, area=list(b.collect_area), inf=b.is_infiltrating))
        env.step(full)
    return rec


def _move(a, H, W):
    d = ge.decode_action(a, H, W)
    if d is None:
        return None
    r, c, direction, half = d
    s = r * W + c
    return (s, s + (-W, 1, W, -1)[direction])


def test_regression_opening_r1_r4():
    H = W = 24
    kind, owner, army = _blank(H, W)
    _put(kind, owner, army, 12, 12, 0, 1, ge.GENERAL)
    _put(kind, owner, army, 23, 0, 1, 1, ge.GENERAL)
    env = ge.GeneralsEnv(1, height=H, width=W, max_ticks=5000, autoreset=False)
    env.set_state(kind, owner, army, np.zeros(1, np.int32))
    rec = _run(env, 101, FloBotAgent(1, 0), IdleAgent(1, 1))
    g = 12 * W + 12
    # R1: nothing through tick 23 (and no update at tick 0)
    assert all(rec[t][0] == [] for t in range(0, 24))
    # R2: 13 moves + phantom at tick 24, a BFS shortest path from the general
    em = rec[24][0]
    assert len(em) == 14 and em[-1] == (None, None) and rec[24][2]["q"] == 14
    path = [em[0][0]] + [e for _, e in em[:-1]]
    assert path[0] == g and all(em[k][1] == em[k + 1][0] for k in range(12))
    assert abs(path[-1] // W - 12) + abs(path[-1] % W - 12) == 13
    # the 12 first moves run on ticks 24..35; the 13th meets a 1-army tile and is dropped
    assert [_move(rec[t][1], H, W) for t in range(24, 36)] == em[:12]
    assert rec[36][1] == env.pass_action and rec[37][1] == env.pass_action
    # R3: DISCOVER-2 first at 38, then once per tick through 49
    assert all(rec[t][0] == [] for t in range(25, 38))
    assert all(len(rec[t][0]) == 1 for t in range(38, 50))
    # R4: SPREAD at 50 and 100: several moves onto visible empty land, one per source
    for t in (50, 100):
        sp = rec[t][0]
        assert len(sp) > 5 and len({s for s, _ in sp}) == len(sp) and rec[t][2]["q"] == len(sp)
    assert all(rec[t][0] == [] for t in range(51, 100))  # no stack off the general


def test_regression_collect_after_spread_r6():
    H = W = 10
    kind, owner, army = _blank(H, W)
    _put(kind, owner, army, 5, 5, 0, 10, ge.GENERAL)
    _put(kind, owner, army, 9, 9, 1, 1, ge.GENERAL)
    for y in range(1, 4):
        for x in range(1, 4):
            _put(kind, owner, army, y, x, 0, 20 if (y, x) == (2, 2) else 2)
    env = ge.GeneralsEnv(1, height=H, width=W, max_ticks=5000, autoreset=False)
    env.set_state(kind, owner, army, np.full(1, 50, np.int32))
    rec = _run(env, 25, FloBotAgent(1, 0), IdleAgent(1, 1))
    N = len(rec[50][0])
    assert N == 9                                  # 8 ring tiles + the general
    for t in range(51, 50 + N):
        assert rec[t][0] == [] and rec[t][2]["area"] == [55]   # recomputed, no COLLECT
    s, e = rec[50 + N][0][0]
    assert s == 22 and e in (12, 23, 32, 21)       # the 20-stack takes its first step


@pytest.mark.parametrize("L", [6, 10])
def test_regression_wave_arrival_r5(L):
    H = W = 12
    kind, owner, army = _blank(H, W)
    _put(kind, owner, army, 1, 1, 0, 30, ge.GENERAL)
    for x in range(2, L):
        _put(kind, owner, army, 1, x, 0, 1)
    _put(kind, owner, army, 1, L, 1, 1)            # the enemy target, next to fog
    _put(kind, owner, army, 10, 10, 1, 5, ge.GENERAL)
    env = ge.GeneralsEnv(1, height=H, width=W, max_ticks=5000, autoreset=False)
    env.set_state(kind, owner, army, np.full(1, 51, np.int32))
    rec = _run(env, 41, FloBotAgent(1, 0), IdleAgent(1, 1))
    t0 = 41 - L + 50
    area = [W + x for x in range(1, L + 1)]
    assert rec[t0 - 1][2]["area"] == area
    steps = {t: rec[t][0] for t in range(51, 91) if rec[t][0]}
    assert steps == {t0 + k: [(area[k], area[k + 1])] for k in range(L - 1)}
    assert max(steps) == 89                          # last emit at a tick = 39 (mod 50)
    assert [_move(rec[t][1], H, W) for t in sorted(steps)] == [m[0] for m in steps.values()]
    assert rec[89][2]["inf"] is True
    assert env.tick[0] == 92 and env.owner[0, 1, L] == 0   # arrived at tick 90


def test_no_fog_peeking():
    env = ge.GeneralsEnv(1, seed=3, max_ticks=1000, autoreset=False)
    env.reset(seed=3)
    agent, opp = FloBotAgent(1, 0), RandomAgent(1, 1, seed=5)
    env2 = ge.GeneralsEnv(1, seed=3, max_ticks=1000, autoreset=False)
    rng = np.random.default_rng(0)
    obs, info = env.reset(seed=3)
    checked = 0
    for _ in range(150):
        t = int(env.tick[0])
        if t >= 1 and t % 7 == 0:
            st = env.get_state()
            vis = env.visible(0, 0)
            kind, owner, army = st["kind"].copy(), st["owner"].copy(), st["army"].copy()
            hidden = ~vis[None] & (kind == ge.PLAIN)
            owner[hidden] = np.where(rng.random(hidden.sum()) < 0.5, -1, 1)
            army[hidden] = rng.integers(0, 60, hidden.sum())
            army[~vis[None] & (kind == ge.CITY)] = 77
            env2.set_state(kind, owner, army, st["tick"])
            v1, v2 = env.api_view(0, 0), env2.api_view(0, 0)
            for k in ("turn", "armies", "terrain", "cities", "generals"):
                assert v1[k] == v2[k]
            b1 = copy.deepcopy(agent.bots[0][0]) if agent.bots[0][0] else FloBot(0, 12, 12)
            b2 = copy.deepcopy(b1)
            o1 = b1.update(t, v1["armies"], v1["terrain"], v1["cities"], v1["generals"])
            o2 = b2.update(t, v2["armies"], v2["terrain"], v2["cities"], v2["generals"])
            assert o1 == o2 and vars(b1).keys() == vars(b2).keys()
            checked += 1
        full = np.zeros((1, 2), np.int64)
        agent.place(agent.act(env), full)
        opp.place(opp.act(env, obs, info["action_mask"]), full)
        obs, r, term, trunc, info = env.step(full)
        if term[0] or trunc[0]:
            break
    assert checked >= 5


def test_agents_api_and_queue_rule():
    env = ge.GeneralsEnv(4, seed=1, max_ticks=300)
    obs, info = env.reset(seed=1)
    fb = FloBotAgent(4, np.array([[0], [1], [0], [1]]))
    rnd = RandomAgent(4, np.array([[1], [0], [1], [0]]), seed=0)
    idle = IdleAgent(4, 0)
    assert idle.act(env).tolist() == [[env.pass_action]] * 4
    for _ in range(60):
        mask = info["action_mask"]
        a_f = fb.act(env, obs, mask)
        a_r = rnd.act(env, obs, mask)
        assert a_f.shape == (4, 1) and a_r.shape == (4, 1)
        for e in range(4):
            # every executed action is legal (or a pass); random never passes needlessly
            assert mask[e, fb.seats[e][0], a_f[e, 0]]
            assert mask[e, rnd.seats[e][0], a_r[e, 0]]
            if mask[e, rnd.seats[e][0], :-1].any():
                assert a_r[e, 0] != env.pass_action
            d = ge.decode_action(int(a_f[e, 0]), 12, 12)
            assert d is None or not d[3]            # FloBot sends full moves only
        full = np.zeros((4, 2), np.int64)
        fb.place(a_f, full)
        rnd.place(a_r, full)
        obs, r, term, trunc, info = env.step(full)
        assert (info["illegal"][np.arange(4), [s[0] for s in fb.seats]] == 0).all()
    assert all(fb.bots[e][0].own_general != -1 for e in range(4))
    fb.reset([0])
    assert fb.bots[0][0] is None and len(fb.queues[0][0]) == 0
    with pytest.raises(ValueError):
        rnd.act(env)
    with pytest.raises(ValueError):
        FloBotAgent(3, np.zeros((2, 1), int))


def test_random_agent_reproducible():
    env = ge.GeneralsEnv(2, seed=0)
    obs, info = env.reset(seed=0)
    a = RandomAgent(2, [0, 1], seed=7).act(env, obs, info["action_mask"])
    b = RandomAgent(2, [0, 1], seed=7).act(env, obs, info["action_mask"])
    assert (a == b).all() and a.shape == (2, 2)


def test_strength_vs_random():
    res = evaluate.match("flobot", "random", 60, seed=11)
    assert res["games"] == 60 and res["win_rate"] >= 0.95, res


def test_flobot_vs_flobot_games_end():
    out = evaluate.play(evaluate.maps(30, 12, 0, 400), [FloBotAgent(30, (0, 1))])
    assert out["terminated"].sum() >= 24
    assert 50 < out["ticks"].mean() < 800
    assert (out["winner"] == 0).any() and (out["winner"] == 1).any()


def test_flobot_on_the_1v1_preset_beats_the_random_mover():
    res = evaluate.match("flobot", "random", 4, seed=2, max_ticks=1000, preset="1v1")
    assert res["wins"] == 4


def test_cli_runs_the_bench_and_points_to_evaluate(capsys):
    assert flobot.main(["bench", "--seconds", "0.2"]) == 0
    assert "FloBot updates/s" in capsys.readouterr().out
    with pytest.raises(SystemExit) as ex:
        flobot.main(["bench", "--seconds", "0"])
    assert ex.value.code == 2 and "--seconds must be positive" in capsys.readouterr().err
    assert flobot.main(["--games", "4"]) == 2
    assert "evaluate.py match flobot" in capsys.readouterr().out


def test_wilson():
    lo, hi = evaluate.wilson(95, 100)
    assert 0.88 < lo < 0.89 and 0.978 < hi < 0.979
    assert evaluate.wilson(0, 10)[0] == 0.0 and evaluate.wilson(10, 10)[1] == pytest.approx(1.0)


def test_agent_resets_bots_on_autoreset():
    env = ge.GeneralsEnv(2, seed=4, max_ticks=30, autoreset=True)
    obs, info = env.reset(seed=4)
    fb = FloBotAgent(2, [0, 1])
    openings = {0: [], 1: []}
    first_bots = [list(r) for r in fb.bots]
    for _ in range(55):        # the slots' second games are at tick 25 afterwards
        full = np.zeros((2, 2), np.int64)
        fb.place(fb.act(env, obs, info["action_mask"]), full)
        for e in range(2):
            if int(env.tick[e]) == 24:
                openings[e].append(fb.last_emitted[e][0])
            if int(env.tick[e]) == 1 and first_bots[e][0] is None:
                first_bots[e] = list(fb.bots[e])
        obs, r, term, trunc, info = env.step(full)
    for e in range(2):
        # two games per slot (truncated at tick 30): a fresh bot opened each of them
        assert len(openings[e]) == 2
        assert all(o and o[-1] == (None, None) for o in openings[e])
        assert fb.bots[e][0] is not first_bots[e][0]
        assert fb.bots[e][0].own_general == int(env.generals[e, 0])


def test_the_engine_and_flobot_run_without_torch():
    """Bot authors who want only the simulator and FloBot need no torch: a game between FloBot and the
    random mover runs with torch made unimportable."""
    import subprocess
    code = ("import sys\n"
            "class NoTorch:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name == 'torch' or name.startswith('torch.'):\n"
            "            raise ImportError('torch is blocked in this test')\n"
            "sys.meta_path.insert(0, NoTorch())\n"
            "import numpy as np, generals_env, flobot\n"
            "env = generals_env.GeneralsEnv(2, seed=0, max_ticks=100, autoreset=False)\n"
            "obs, info = env.reset()\n"
            "players = [flobot.FloBotAgent(2, 0), flobot.RandomAgent(2, 1, seed=0)]\n"
            "while info['active'].any():\n"
            "    actions = np.full((2, 2), env.pass_action)\n"
            "    for p in players:\n"
            "        p.place(p.act(env, obs, info['action_mask'], info['active']), actions)\n"
            "    obs, reward, terminated, truncated, info = env.step(actions)\n"
            "assert 'torch' not in sys.modules\n"
            "print('ok', int(env.tick.max()))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ok")
