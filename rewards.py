"""The reward PPO trains on in generals: the paper's reward and the shaping added to it.

``GeneralsReward`` pays the paper's reward (+1 win, -1 loss, -step_penalty on every other tick),
plus, each where a stage asks for it, an achievement bonus for land gained in a ``region_mask``
area (CSP's first sub-policy and the held-out agents) and potential-based shaping on the
``potential`` of a 1v1 position (its army, land and city balance, ``POTENTIAL_TERMS``).
A ``style`` generalises the region: an achievement statistic of a position (``achievement``:
land in a half, land in contact with the enemy, cities, army at home) whose gains are paid.
Evaluations report the paper's reward alone (``evaluate.play``).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

import generals_env


REGIONS = ("top", "left", "right", "all", "bottom")
# achievement styles beyond a region's land (csp.py --csp-styles): each is a statistic of a 1v1
# position whose gains the bonus pays (``achievement``)
STYLES = (*REGIONS, "rush", "cities", "defence")
# what one unit of each non-region statistic is worth in tiles of land, so that one --achievement-coef
# suits every style: a city as much as 5 tiles, finding the enemy general as much as 10, 10 army at home as 1 tile
CITY_TILES, FOUND_GENERAL_TILES, ARMY_PER_TILE = 5.0, 10.0, 10.0


def region_mask(region: str, height: int, width: int) -> np.ndarray:
    """(H, W) bool: the tiles an achievement reward counts."""
    rows, cols = np.indices((height, width))
    masks = {"top": rows < height // 2, "left": cols < width // 2, "right": cols >= width - width // 2,
             "all": np.ones((height, width), dtype=bool), "bottom": rows >= height - height // 2}
    if region not in masks:
        raise ValueError(f"unknown achievement region {region!r}; choose from {', '.join(REGIONS)}")
    return masks[region]


def near(mask: np.ndarray) -> np.ndarray:
    """(n, H, W) bool: the tiles of ``mask`` (n, H, W) and those 4-adjacent to one."""
    grown = mask.copy()
    grown[:, 1:] |= mask[:, :-1]
    grown[:, :-1] |= mask[:, 1:]
    grown[:, :, 1:] |= mask[:, :, :-1]
    grown[:, :, :-1] |= mask[:, :, 1:]
    return grown


def achievement(env, style: str) -> np.ndarray:
    """(n_envs, 2) float: the statistic of a 1v1 position whose gains a ``style``'s bonus pays, in tiles:
    a region (REGIONS): own land there; rush: own land 4-adjacent to the enemy's, plus FOUND_GENERAL_TILES
    once an own tile is 4-adjacent to the enemy general (found and under attack); cities: CITY_TILES per
    city held (the general excluded); defence: own army on the general's tile and the tiles 4-adjacent to
    it, ARMY_PER_TILE army a tile. Reads the true state, as the potential does."""
    if style not in STYLES:
        raise ValueError(f"unknown achievement style {style!r}; choose from {', '.join(STYLES)}")
    owner, seats = env.owner, range(env.n_players)
    if style in REGIONS:
        area = region_mask(style, env.height, env.width)
        return np.stack([((owner == p) & area).sum(axis=(1, 2)) for p in seats], axis=1).astype(np.float64)
    if env.n_players != 2:
        raise ValueError(f"the {style} style is defined for 1v1 games, not {env.n_players} players")
    general = env.kind == generals_env.GENERAL
    if style == "rush":
        out = []
        for p in seats:
            mine, theirs = owner == p, owner == 1 - p
            contact = (mine & near(theirs)).sum(axis=(1, 2))
            found = (near(mine) & theirs & general).any(axis=(1, 2))
            out.append(contact + FOUND_GENERAL_TILES * found)
        return np.stack(out, axis=1).astype(np.float64)
    if style == "cities":
        city = env.kind == generals_env.CITY
        return np.stack([CITY_TILES * ((owner == p) & city).sum(axis=(1, 2)) for p in seats], axis=1).astype(float)
    home = [near((owner == p) & general) & (owner == p) for p in seats]
    return np.stack([(env.army * home[p]).sum(axis=(1, 2)) / ARMY_PER_TILE for p in seats], axis=1).astype(float)


# the terms of the potential and their weights (Straka and Schmid 2025)
POTENTIAL_TERMS = {"army": 0.3, "land": 0.3, "cities": 0.4}


def potential_terms(terms: Sequence[str] | str) -> tuple[str, ...]:
    """A subset of POTENTIAL_TERMS, from a sequence or a comma-separated string; unknown or repeated names are
    refused (a repeated term would count twice)."""
    names = tuple(t.strip() for t in terms.split(",")) if isinstance(terms, str) else tuple(terms)
    unknown = [t for t in names if t not in POTENTIAL_TERMS]
    if unknown or not names or len(set(names)) < len(names):
        raise ValueError(f"shaping terms must be some of {', '.join(POTENTIAL_TERMS)}, got {', '.join(names) or 'none'}")
    return names


def potential(env, terms: Sequence[str] = tuple(POTENTIAL_TERMS)) -> np.ndarray:
    """Phi for a 1v1 position, (n_envs, 2), antisymmetric (Phi_1 = -Phi_0), in [-1, 1]:
    0.3 clip(log(army ratio) / log 1.6, -1, 1) + 0.3 clip(log(land ratio) / log 1.3, -1, 1)
    + 0.4 (own cities - enemy cities) / cities on the map (Straka and Schmid 2025), or the sum of
    those of ``terms`` (army, land, cities) alone, at the same weights. It reads the true state,
    which a reward may: the policy still sees only its observation."""
    if env.n_players != 2:
        raise ValueError(f"potential-based shaping is defined for 1v1 games, not {env.n_players} players")
    owner, army, city = env.owner, env.army, env.kind == generals_env.CITY
    mine, theirs = owner == 0, owner == 1
    total = lambda x: x.sum(axis=(1, 2)).astype(np.float64)  # noqa: E731
    log_ratio = lambda a, b: np.log(np.maximum(a, 1.0) / np.maximum(b, 1.0))  # noqa: E731
    value = dict(army=lambda: np.clip(log_ratio(total(army * mine), total(army * theirs)) / np.log(1.6), -1, 1),
                 land=lambda: np.clip(log_ratio(total(mine), total(theirs)) / np.log(1.3), -1, 1),
                 cities=lambda: (total(city & mine) - total(city & theirs)) / np.maximum(total(city), 1.0))
    phi0 = sum(POTENTIAL_TERMS[t] * value[t]() for t in potential_terms(terms))
    return np.stack([phi0, -phi0], axis=1)


class GeneralsReward:
    """The paper's reward (+1 win, -1 loss, -step_penalty on every tick that ends no game),
    plus, with ``style`` (a region or another of STYLES), an achievement bonus of ``coef`` per
    unit the style's ``achievement`` statistic gains (and -coef per unit lost), paid as it changes
    and never taken back at a game's end, so that it changes what is optimal (the land held in a
    region, the cities held, ...); ``coef`` may be changed between steps (csp.py anneals it);
    plus, with ``shaping`` > 0, potential-based shaping ``shaping * (gamma Phi(s') - Phi(s))``
    with Phi(s') = 0 once the game has ended, which leaves the optimal policy unchanged (Ng,
    Harada and Russell 1999); Phi is ``potential`` over ``terms`` (all three by default).

    Called by ppo.train as reward_fn(env, reward, terminated, truncated, info) -> (n_envs, n_players).
    """

    def __init__(self, step_penalty: float, style: str | None = None, coef: float = 0.0,
                 shaping: float = 0.0, gamma: float = 0.995, terms: Sequence[str] = tuple(POTENTIAL_TERMS)):
        if style is not None and style not in STYLES:
            raise ValueError(f"unknown achievement style {style!r}; choose from {', '.join(STYLES)}")
        self.step_penalty, self.style, self.coef = step_penalty, style, coef
        self.shaping, self.gamma, self.terms = shaping, gamma, potential_terms(terms)
        self.previous = None  # (n_envs, n_players) the style's statistic after the last step
        self.previous_potential = None  # (n_envs, n_players) Phi after the last step; None: game starts

    def __call__(self, env, reward, terminated, truncated, info) -> np.ndarray:
        shaped = np.where(terminated[:, None], reward, reward - self.step_penalty).astype(np.float32)
        ended = terminated | truncated  # those slots already hold a new game: nothing carries across games
        if self.shaping:
            phi = potential(env, self.terms)
            # every game starts symmetric (one general each, army 1, no cities): Phi(s_0) = 0
            before = np.zeros_like(phi) if self.previous_potential is None else self.previous_potential
            after = np.where(ended[:, None], 0.0, self.gamma * phi)
            shaped += (self.shaping * (after - before)).astype(np.float32)
            self.previous_potential = phi  # of the new game's first state where a game ended
        if self.style is None:
            return shaped
        statistic = achievement(env, self.style)
        if self.previous is not None:
            shaped += np.where(ended[:, None], 0.0, self.coef * (statistic - self.previous)).astype(np.float32)
        self.previous = statistic
        return shaped
