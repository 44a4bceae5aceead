"""Iterated Rock-Paper-Scissors (paper section 4.2): a batched env, scripted players, exact game theory.

Actions 0 rock, 1 paper, 2 scissors; ``beats(a) = (a + 1) % 3``. A game is two turns;
the final reward is +1 for winning more turns than the opponent, -1 for fewer, 0 for
equal. Each player observes the turn one-hot and one-hots of its own and the
opponent's turn-1 action (zeros on turn 1).

Every two-turn policy is a table (``PolicyTable``): turn-1 probabilities, and turn-2
probabilities for each of the 9 turn-1 histories. Evaluation, best responses and
exploitability are computed exactly from tables; sampling is only used to test that
the env agrees with them. The networks that play it are in nets.py (``nets.TablePolicy`` plays a
table, ``nets.SymmetricPolicy`` is the sub-policies' network, ``nets.network_table`` reads a
network's table).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_ACTIONS = 3
N_TURNS = 2
OBS_DIM = N_TURNS + 2 * N_ACTIONS  # turn one-hot, own turn-1 one-hot, opponent turn-1 one-hot


def beats(a, k: int = 1):
    """The move that beats ``a``, applied ``k`` times (works on ints and arrays)."""
    return (a + k) % 3


def turn_outcome(a, b):
    """+1 if move a beats move b, -1 if b beats a, 0 on a tie (ints or arrays)."""
    return (a - b + 1) % 3 - 1


class RPSEnv:
    """``n_envs`` independent two-player games stepped together, the GeneralsEnv interface.

    reset(seed) -> obs (n_envs, 2, OBS_DIM) int16, info
    step(actions (n_envs, 2) int) -> obs, reward (n_envs, 2) float32, terminated (n_envs,) bool,
        truncated (n_envs,) bool (always False), info with "action_mask" (n_envs, 2, 3) bool
        (all legal) and "winner" (n_envs,) int (-1 for a draw or a game still running).
    Games reset themselves: after the last turn ``obs`` is the first observation of the next game.
    The game has no randomness of its own, so ``seed`` only exists for the shared interface.
    """

    n_players = 2

    def __init__(self, n_envs: int):
        if n_envs < 1:
            raise ValueError(f"RPSEnv needs n_envs >= 1, got {n_envs}")
        self.n_envs = n_envs
        self.turn = np.zeros(n_envs, dtype=np.int64)
        self.first = np.full((n_envs, 2), -1, dtype=np.int64)  # turn-1 moves, -1 before they exist
        self.score = np.zeros(n_envs, dtype=np.int64)  # turns won minus turns lost, seat 0's view

    def _obs(self) -> np.ndarray:
        obs = np.zeros((self.n_envs, 2, OBS_DIM), dtype=np.int16)
        obs[np.arange(self.n_envs), :, self.turn] = 1
        played = self.first[:, 0] >= 0
        for seat in range(2):
            rows = np.flatnonzero(played)
            obs[rows, seat, N_TURNS + self.first[rows, seat]] = 1
            obs[rows, seat, N_TURNS + N_ACTIONS + self.first[rows, 1 - seat]] = 1
        return obs

    def _info(self, winner: np.ndarray) -> dict:
        return {"action_mask": np.ones((self.n_envs, 2, N_ACTIONS), dtype=bool), "winner": winner}

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:
        self.turn[:], self.first[:], self.score[:] = 0, -1, 0
        return self._obs(), self._info(np.full(self.n_envs, -1))

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        actions = np.asarray(actions)
        if actions.shape != (self.n_envs, 2) or not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"actions must be an integer array of shape {(self.n_envs, 2)}, "
                             f"got {actions.dtype} {actions.shape}")
        if ((actions < 0) | (actions >= N_ACTIONS)).any():
            raise ValueError(f"actions must be 0 (rock), 1 (paper) or 2 (scissors), got {np.unique(actions)}")
        self.score += turn_outcome(actions[:, 0], actions[:, 1])
        starting = self.turn == 0
        self.first[starting] = actions[starting]
        self.turn += 1
        done = self.turn == N_TURNS
        sign = np.sign(self.score) * done
        reward = np.stack([sign, -sign], axis=1).astype(np.float32)
        winner = np.where(sign > 0, 0, np.where(sign < 0, 1, -1))
        self.turn[done], self.first[done], self.score[done] = 0, -1, 0
        return self._obs(), reward, done, np.zeros(self.n_envs, dtype=bool), self._info(winner)


# --------------------------------------------------------------------------- policy tables


@dataclass(frozen=True)
class PolicyTable:
    """A two-turn RPS policy. turn1: (3,) P(a1); turn2: (3, 3, 3) P(a2 | own a1, opponent b1)."""

    turn1: np.ndarray
    turn2: np.ndarray

    def __post_init__(self):
        for name, shape in (("turn1", (3,)), ("turn2", (3, 3, 3))):
            p = np.asarray(getattr(self, name), dtype=np.float64)
            if p.shape != shape or not np.isfinite(p).all() or (p < -1e-9).any() \
                    or not np.allclose(p.sum(-1), 1.0, atol=1e-6):
                raise ValueError(f"PolicyTable.{name} must be probabilities of shape {shape} summing to 1 "
                                 f"over the last axis, got {np.round(p, 4).tolist()}")
            p = p.clip(min=0)
            object.__setattr__(self, name, p / p.sum(-1, keepdims=True))

    def to_json(self) -> dict:
        return {"turn1": self.turn1.tolist(), "turn2": self.turn2.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> "PolicyTable":
        return cls(np.asarray(d["turn1"]), np.asarray(d["turn2"]))


FIXED_MOVE = {"rock_only": 0, "paper_only": 1, "scissors_only": 2}
COUNTER_DEPTH = {"repeat": 6, "counter": 1, **{f"counter_{k}": k for k in range(1, 7)}}
SCRIPTED_NAMES = [*FIXED_MOVE, *COUNTER_DEPTH]


def scripted_table(name: str) -> PolicyTable:
    """The scripted players. Turn 1 is uniform unless the move is fixed.

    rock_only / paper_only / scissors_only: always that move. repeat: turn 2 repeats its own
    turn-1 move x. counter_k (k = 1..6; "counter" = counter_1): with y the opponent's turn-1
    move, plays beats^k(y) for odd k and beats^k(x) for even k, so counter_6 = repeat.
    """
    turn1, turn2 = np.full(3, 1 / 3), np.zeros((3, 3, 3))
    if name in FIXED_MOVE:
        turn1 = np.eye(3)[FIXED_MOVE[name]]
        turn2[..., FIXED_MOVE[name]] = 1.0
        return PolicyTable(turn1, turn2)
    if name not in COUNTER_DEPTH:
        raise ValueError(f"unknown scripted RPS player {name!r}; known: {', '.join(SCRIPTED_NAMES)}")
    k = COUNTER_DEPTH[name]
    x, y = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")  # own, opponent turn-1 moves
    move = beats(y, k) if k % 2 else beats(x, k)
    turn2[x, y, move] = 1.0
    return PolicyTable(turn1, turn2)


# Table 2's test opponents, in the paper's column order.
TEST_OPPONENTS = {"R": "rock_only", "P": "paper_only", "S": "scissors_only", "repeat": "repeat",
                  "c": "counter_1", "c2": "counter_2", "c3": "counter_3", "c4": "counter_4"}

# GAME_REWARD[a1, b1, a2, b2]: the final reward of the player who played a1, a2.
_a1, _b1, _a2, _b2 = np.meshgrid(*[np.arange(3)] * 4, indexing="ij")
GAME_REWARD = np.sign(turn_outcome(_a1, _b1) + turn_outcome(_a2, _b2)).astype(np.float64)


def expected_reward(a: PolicyTable, b: PolicyTable) -> float:
    """Exact expected final reward of ``a`` against ``b``, in [-1, 1]."""
    return float(np.einsum("x,y,xyu,yxv,xyuv->", a.turn1, b.turn1, a.turn2, b.turn2, GAME_REWARD))


def win_rate(a: PolicyTable, b: PolicyTable) -> float:
    """Exact (wins + draws/2) / games of ``a`` against ``b``. Rewards lie in {-1, 0, 1}, so
    P(win) - P(loss) = E[reward] and the win rate is (1 + E[reward]) / 2."""
    return (1.0 + expected_reward(a, b)) / 2.0


def best_response(b: PolicyTable) -> tuple[PolicyTable, float]:
    """A deterministic best response to ``b`` and its exact expected reward.

    Backward induction: at each history (x, y) pick the turn-2 move with the highest
    expected reward against b's turn-2 distribution at (y, x); then pick the turn-1 move
    with the highest expectation over b's turn-1 move.
    """
    turn2_value = np.einsum("yxv,xyuv->xyu", b.turn2, GAME_REWARD)  # (own x, opp y, own a2)
    history_value = turn2_value.max(-1)  # (x, y)
    turn1_value = history_value @ b.turn1  # (x,)
    best_first = int(turn1_value.argmax())
    return PolicyTable(np.eye(3)[best_first], np.eye(3)[turn2_value.argmax(-1)]), float(turn1_value[best_first])


def exploitability(t: PolicyTable) -> float:
    """The best response's expected reward against ``t``: 0 at the equilibrium (uniform), 1 for rock_only."""
    return best_response(t)[1]


def payoff_matrix(tables: list[PolicyTable]) -> np.ndarray:
    """(n, n) exact expected reward of table i (row) against table j (column); antisymmetric."""
    return np.array([[expected_reward(a, b) for b in tables] for a in tables])


def mixture_table(tables: list[PolicyTable], weights) -> PolicyTable:
    """The behavioural table of playing table i with probability weights[i] for a whole game.

    By Kuhn's theorem the mixture equals the behavioural policy whose turn-2 distribution
    at (x, y) weights each table by the probability that it played the observed own move x
    (the opponent's y carries no information about which table was drawn):
        turn1[x] = sum_i w_i p_i[x],  turn2[x, y] = sum_i w_i p_i[x] q_i[x, y] / turn1[x].
    Both play identically against every opponent, so its exploitability is the mixture's.
    Own moves the mixture never plays get a uniform (never used) turn-2 row.
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (len(tables),) or (w < -1e-9).any() or not np.isclose(w.sum(), 1.0, atol=1e-6):
        raise ValueError(f"mixture weights must be {len(tables)} non-negative numbers summing to 1, got {weights}")
    p = np.stack([t.turn1 for t in tables])  # (n, 3)
    q = np.stack([t.turn2 for t in tables])  # (n, 3, 3, 3)
    reach = w[:, None] * p  # (n, x) joint P(table i, own move x)
    turn1 = reach.sum(0)
    joint = np.einsum("ix,ixyu->xyu", reach, q)
    turn2 = np.where(turn1[:, None, None] > 0, joint / np.maximum(turn1, 1e-300)[:, None, None], 1 / 3)
    return PolicyTable(turn1, turn2)


# --------------------------------------------------------------------------- observations, for the networks (nets.py)


def observation_parts(obs):
    """(B, OBS_DIM) observations, numpy or torch -> their turn one-hot (B, N_TURNS), own turn-1 move
    one-hot (B, 3) and opponent's turn-1 move one-hot (B, 3), as views."""
    return obs[:, :N_TURNS], obs[:, N_TURNS:N_TURNS + N_ACTIONS], obs[:, N_TURNS + N_ACTIONS:]


def probe_observations() -> np.ndarray:
    """(10, OBS_DIM) int16: the turn-1 observation, then turn 2 after each history (x, y), x-major."""
    obs = np.zeros((10, OBS_DIM), dtype=np.int16)
    obs[0, 0] = 1
    for x in range(3):
        for y in range(3):
            row = 1 + 3 * x + y
            obs[row, 1] = 1
            obs[row, N_TURNS + x] = 1
            obs[row, N_TURNS + N_ACTIONS + y] = 1
    return obs
