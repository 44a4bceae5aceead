"""Random generals.io maps: the tile codes every module shares, the map distributions (the paper's
12x12 setting and real 1v1 statistics) and a vectorised generator that draws many maps at once.

Imports no other module of the project: the engine (generals_env.py) and the drawing (render.py)
build on it.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

PLAIN, MOUNTAIN, CITY, GENERAL = 0, 1, 2, 3   # a tile's kind
NEUTRAL = -1                                  # the owner of unowned land
MAX_PLAYERS = 16  # real custom games have up to 16

# Real 1v1 board sides and their counts over 807 real games (rules spec section 11).
_REAL_1V1_WIDTHS = {18: 248, 19: 184, 20: 126, 21: 114, 22: 91, 23: 43}
_REAL_1V1_HEIGHTS = {18: 252, 19: 186, 20: 130, 21: 122, 22: 71, 23: 46}


@dataclasses.dataclass(frozen=True)
class MapSpec:
    """Distribution of random maps. Ranges are inclusive; one draw per map."""
    height: int = 12
    width: int = 12
    mountain_fraction: tuple = (0.18, 0.22)
    n_cities: tuple = (4, 6)
    city_army: tuple = (40, 50)
    min_general_distance: int = 9      # Manhattan
    ten_city_probability: float = -1.0  # 1v1 preset only: P(10 cities) else 11; <0 = uniform range


def _draw_side(counts: dict, rng: np.random.Generator) -> int:
    sides = np.array(list(counts))
    weights = np.array(list(counts.values()), dtype=float)
    return int(rng.choice(sides, p=weights / weights.sum()))


def make_map_spec(preset, height, width, rng) -> MapSpec:
    """The map distribution for a preset.

    preset None: the paper's 12x12 1v1 setting (about 20% mountains, 4-6 cities of 40-50, generals
    at least 9 apart), scaled to other board sizes. preset "1v1": real generals.io 1v1 statistics;
    the board size is drawn once from the real size distribution unless height/width are given
    (one size per environment, since a batch shares its observation shape).
    """
    if preset is None:
        height, width = height or 12, width or 12
        area = height * width
        cities = 5 * area / 144
        return MapSpec(height, width, (0.18, 0.22),
                       (max(0, round(cities) - 1), max(0, round(cities) + 1)), (40, 50),
                       max(1, round(0.375 * (height + width))))
    if preset == "1v1":
        height = height or _draw_side(_REAL_1V1_HEIGHTS, rng)
        width = width or _draw_side(_REAL_1V1_WIDTHS, rng)
        return MapSpec(height, width, (0.17, 0.26), (10, 11), (40, 50), 15, 0.45)
    raise ValueError(f"unknown map preset {preset!r}; choose None (paper 12x12) or '1v1'")


_CROSS_IN_PLANE = np.zeros((3, 3, 3), dtype=bool)
_CROSS_IN_PLANE[1] = [[0, 1, 0], [1, 1, 1], [0, 1, 0]]   # 4-connectivity, never across maps


def generate_maps(spec: MapSpec, count: int, n_players: int, rng: np.random.Generator):
    """Draw `count` random maps at once.

    Returns (kind, owner, army), each (count, H*W) (int8, int8, int32). Maps whose generals are
    not joined by a path free of mountains and cities are rejected and redrawn. On boards too
    small for the spec, a plain board with generals in the corners is used after many failures.
    """
    H, W, N = spec.height, spec.width, spec.height * spec.width
    if n_players > N:
        raise ValueError(f"{n_players} players do not fit on a {H}x{W} board")
    rows, cols = np.divmod(np.arange(N), W)
    kinds, owners, armies = [], [], []
    have, attempts = 0, 0
    while have < count:
        attempts += 1
        if attempts > 50:
            kind, owner, army = _fallback_map(H, W, n_players, count - have)
            kinds.append(kind)
            owners.append(owner)
            armies.append(army)
            break
        batch = max(2 * (count - have), 16)
        fraction = rng.uniform(*spec.mountain_fraction, size=batch)
        n_mountains = np.round(fraction * N).astype(np.int64)
        rank = np.argsort(rng.random((batch, N)), axis=1).argsort(axis=1)
        mountain = rank < n_mountains[:, None]

        free = ~mountain
        ok = np.ones(batch, dtype=bool)
        generals = np.zeros((batch, n_players), dtype=np.int64)
        min_dist = np.full((batch, N), N * 4, dtype=np.int64)
        for p in range(n_players):
            candidates = free & (min_dist >= (spec.min_general_distance if p else 0))
            ok &= candidates.any(axis=1)
            keys = np.where(candidates, rng.random((batch, N)), -1.0)
            g = keys.argmax(axis=1)
            generals[:, p] = g
            free[np.arange(batch), g] = False
            dist = np.abs(rows[None] - rows[g][:, None]) + np.abs(cols[None] - cols[g][:, None])
            min_dist = np.minimum(min_dist, dist)

        if spec.ten_city_probability >= 0:
            n_cities = np.where(rng.random(batch) < spec.ten_city_probability, 10, 11)
        else:
            n_cities = rng.integers(spec.n_cities[0], spec.n_cities[1] + 1, size=batch)
        city_keys = np.where(free, rng.random((batch, N)), -1.0)
        city_rank = np.argsort(-city_keys, axis=1).argsort(axis=1)
        city = (city_rank < n_cities[:, None]) & free
        ok &= city.sum(axis=1) == n_cities

        labels, _ = ndimage.label((~mountain & ~city).reshape(batch, H, W), _CROSS_IN_PLANE)
        labels = labels.reshape(batch, N)
        general_labels = np.take_along_axis(labels, generals, axis=1)
        ok &= (general_labels == general_labels[:, :1]).all(axis=1) & (general_labels[:, 0] > 0)

        kind = np.where(mountain, MOUNTAIN, np.where(city, CITY, PLAIN)).astype(np.int8)
        owner = np.full((batch, N), NEUTRAL, dtype=np.int8)
        army = np.where(city, rng.integers(spec.city_army[0], spec.city_army[1] + 1,
                                           size=(batch, N)), 0).astype(np.int32)
        # Generals are placed in sequence (the first uniformly, the next far from it), so which
        # player gets which spawn is shuffled: no seat is favoured by the map distribution.
        seat_of_spawn = np.argsort(rng.random((batch, n_players)), axis=1)
        for k in range(n_players):
            index = (np.arange(batch), generals[:, k])
            kind[index], owner[index], army[index] = GENERAL, seat_of_spawn[:, k], 1
        take = np.flatnonzero(ok)[:count - have]
        kinds.append(kind[take])
        owners.append(owner[take])
        armies.append(army[take])
        have += len(take)
    return np.concatenate(kinds), np.concatenate(owners), np.concatenate(armies)


def _fallback_map(H, W, n_players, count):
    """A plain board with the generals spread along the perimeter (for tiny boards)."""
    N = H * W
    kind = np.zeros((count, N), dtype=np.int8)
    owner = np.full((count, N), NEUTRAL, dtype=np.int8)
    army = np.zeros((count, N), dtype=np.int32)
    corners = [0, N - 1, W - 1, N - W] + [i for i in range(N) if i not in (0, N - 1, W - 1, N - W)]
    for p in range(n_players):
        kind[:, corners[p]], owner[:, corners[p]], army[:, corners[p]] = GENERAL, p, 1
    return kind, owner, army
