"""GeneralsEnv(memory=True): the memory planes against a slow reference written from
MEMORY_PLANES, fog safety, and memory that starts empty with every game."""
import numpy as np
import pytest

import generals_env as ge
from generals_env import CITY, GENERAL, MOUNTAIN, NEUTRAL, GeneralsEnv
from test_generals_env import random_state, reference_view

MEMORY = {name: ge.N_CHANNELS + j for j, name in enumerate(ge.MEMORY_PLANES)}


class ReferenceMemory:
    """What one player has seen and done in one game, tile by tile, from its own views only:
    ``update(view, tick, executed_move)`` with view = the classic planes (C, H, W)."""

    def __init__(self, H, W, p):
        self.H, self.W, self.p = H, W, p
        self.seen_tick = np.full((H, W), -1)
        self.last_enemy = np.zeros((H, W), bool)
        self.last_army = np.zeros((H, W), np.int64)
        self.last_kind = np.full((H, W), -1)   # MOUNTAIN, CITY, GENERAL (an enemy's) or PLAIN as seen
        self.prev_army = np.full((H, W), -1)
        self.moves = []                        # executed moves, latest first: (source, destination, half)

    def planes(self, view, tick):
        v = {name: view[j] for j, name in enumerate(ge.OBS_PLANES)}
        visible = v["fog"] == 0
        army = v["own_army"] + v["enemy_army"] + v["neutral_army"]
        out = {name: np.zeros((self.H, self.W), np.int64) for name in ge.MEMORY_PLANES}
        out["tick"][:] = tick
        for m, (src, dst, half) in enumerate(self.moves[:ge.TRAIL_MOVES]):
            rank = ge.TRAIL_MOVES - m
            for name, tile, on in (("move_src_trail", src, True), ("move_dst_trail", dst, True),
                                   ("move_half_trail", src, half)):
                r, c = divmod(tile, self.W)
                if on:
                    out[name][r, c] = max(out[name][r, c], rank)
        for r in range(self.H):
            for c in range(self.W):
                if visible[r, c]:
                    before = self.prev_army[r, c]
                    if before >= 0:
                        out["army_gain"][r, c] = max(army[r, c] - before, 0)
                        out["army_loss"][r, c] = max(before - army[r, c], 0)
                    self.seen_tick[r, c] = tick
                    self.last_enemy[r, c] = v["enemy"][r, c] == 1
                    self.last_army[r, c] = army[r, c]
                    self.last_kind[r, c] = (MOUNTAIN if v["mountain"][r, c] else CITY if v["city"][r, c]
                                            else GENERAL if v["enemy_general"][r, c] or v["own_general"][r, c]
                                            else ge.PLAIN)
                    self.prev_army[r, c] = army[r, c]
                else:
                    self.prev_army[r, c] = -1
                seen = self.seen_tick[r, c] >= 0
                fogged = seen and not visible[r, c]
                out["ever_seen"][r, c] = seen
                out["fog_age"][r, c] = tick - self.seen_tick[r, c] if fogged else 0
                out["remembered_enemy"][r, c] = fogged and self.last_enemy[r, c]
                out["remembered_army"][r, c] = self.last_army[r, c] if fogged else 0
                out["known_mountain"][r, c] = fogged and self.last_kind[r, c] == MOUNTAIN
                out["known_city"][r, c] = fogged and self.last_kind[r, c] == CITY
                out["known_enemy_general"][r, c] = seen and self.last_kind[r, c] == GENERAL and self.last_enemy[r, c]
        return np.stack([out[name] for name in ge.MEMORY_PLANES])


def executed(action, illegal, W, pass_action):
    if action == pass_action or illegal:
        return None
    source, direction = action // 8, (action // 2) % 4
    r, c = divmod(source, W)
    return source, (r + ge.DIRECTION_ROW[direction]) * W + c + ge.DIRECTION_COL[direction], action % 2 == 1


@pytest.mark.parametrize("n_players, side", [(2, 5), (2, 8), (3, 6)])
def test_memory_planes_match_the_reference_over_random_games(n_players, side):
    """Random legal play from crowded random boards, with captures and resets, tick by tick."""
    n_envs, n_ticks = 12, 90
    env = GeneralsEnv(n_envs, height=side, width=side, n_players=n_players, max_ticks=150, seed=side,
                      memory=True, autoreset=True)
    rng = np.random.default_rng(side * 7 + n_players)
    refs, covered = None, np.zeros(len(ge.MEMORY_PLANES), bool)
    for t in range(n_ticks):
        if t % 30 == 0:
            obs, info = env.set_state(*random_state(n_envs, side, n_players, rng))
            refs = [[ReferenceMemory(side, side, p) for p in range(n_players)] for _ in range(n_envs)]
            state = env.get_state()
        else:
            mask = info["action_mask"]
            actions = np.array([[rng.choice(np.flatnonzero(mask[e, p])) for p in range(n_players)]
                                for e in range(n_envs)])
            obs, _, terminated, truncated, info = env.step(actions)
            state = env.get_state()
            for e in range(n_envs):
                if terminated[e] or truncated[e]:   # a new game in this slot: a fresh memory
                    refs[e] = [ReferenceMemory(side, side, p) for p in range(n_players)]
                    continue
                for p in range(n_players):
                    move = executed(actions[e, p], info["illegal"][e, p], side, env.pass_action)
                    if move is not None:
                        refs[e][p].moves.insert(0, move)
        for e in range(n_envs):
            for p in range(n_players):
                view, _ = reference_view(state["kind"][e], state["owner"][e], state["army"][e],
                                         int(state["tick"][e]), p, n_players)
                assert (obs[e, p, :ge.N_CHANNELS] == view).all()
                expected = refs[e][p].planes(view, int(state["tick"][e]))
                covered |= expected.reshape(len(expected), -1).any(axis=1)
                assert (obs[e, p, ge.N_CHANNELS:] == expected).all(), (t, e, p, [
                    name for j, name in enumerate(ge.MEMORY_PLANES) if (obs[e, p, ge.N_CHANNELS + j] != expected[j]).any()])
    assert covered.all(), [name for name, c in zip(ge.MEMORY_PLANES, covered) if not c]  # every plane was exercised


def perturb_hidden(kind, owner, army, p, rng):
    """A copy of one board that differs only where player p cannot see and its public totals
    cannot tell: two fogged enemy tiles swap armies, fogged neutral cities change army, and a
    fogged mountain and a fogged city swap places (fog shows both as an obstacle)."""
    kind, owner, army = kind.copy(), owner.copy(), army.copy()
    H, W = kind.shape
    visible = np.zeros((H, W), bool)
    for r, c in zip(*np.nonzero(owner == p)):
        visible[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = True
    hidden_enemy = np.flatnonzero(~visible.reshape(-1) & (owner.reshape(-1) >= 0) & (owner.reshape(-1) != p)
                                  & (kind.reshape(-1) != GENERAL))
    flat_army, flat_kind, flat_owner = army.reshape(-1), kind.reshape(-1), owner.reshape(-1)
    if len(hidden_enemy) >= 2:
        a, b = rng.choice(hidden_enemy, 2, replace=False)
        if flat_owner[a] == flat_owner[b]:
            flat_army[a], flat_army[b] = flat_army[b], flat_army[a]
    cities = np.flatnonzero(~visible.reshape(-1) & (flat_kind == CITY) & (flat_owner == NEUTRAL))
    flat_army[cities] = rng.integers(30, 60, size=len(cities))
    mountains = np.flatnonzero(~visible.reshape(-1) & (flat_kind == MOUNTAIN))
    if len(mountains) and len(cities):
        m, c = rng.choice(mountains), rng.choice(cities)
        flat_kind[m], flat_army[m], flat_kind[c], flat_army[c] = CITY, 45, MOUNTAIN, 0
    return kind, owner, army


def test_memory_planes_are_fog_safe():
    """Thousands of games: two boards that differ only in what player 0 cannot see, the same moves
    for player 0 and passes for player 1, give player 0 the same planes, memory included, on every
    tick on which its classic view has been the same so far."""
    n_envs, ticks = 1000, 40
    rng = np.random.default_rng(0)
    base = GeneralsEnv(n_envs, seed=1, memory=True, autoreset=False)
    obs, info = base.reset()
    mover = ge.RandomLegalMover(seed=3)
    for _ in range(25):  # some land and armies, mostly still in fog of each other
        obs, _, _, _, info = base.step(mover(info["action_mask"]))
    state = base.get_state()
    hidden = [perturb_hidden(state["kind"][e], state["owner"][e], state["army"][e], 0, rng) for e in range(n_envs)]
    a, b = GeneralsEnv(n_envs, seed=1, memory=True, autoreset=False), GeneralsEnv(n_envs, seed=1, memory=True,
                                                                                   autoreset=False)
    obs_a, info_a = a.set_state(state["kind"], state["owner"], state["army"], state["tick"])
    obs_b, info_b = b.set_state(*(np.stack([h[j] for h in hidden]) for j in range(3)), state["tick"])
    same_so_far = np.ones(n_envs, bool)
    compared = 0
    for _ in range(ticks):
        same_so_far &= (obs_a[:, 0, :ge.N_CHANNELS] == obs_b[:, 0, :ge.N_CHANNELS]).all(axis=(1, 2, 3))
        same_so_far &= info_a["active"] & info_b["active"]
        assert (obs_a[same_so_far, 0] == obs_b[same_so_far, 0]).all()
        compared += same_so_far.sum()
        actions = mover(info_a["action_mask"])
        actions[:, 1] = a.pass_action
        obs_a, _, _, _, info_a = a.step(actions)
        obs_b, _, _, _, info_b = b.step(actions)
    assert compared > n_envs * ticks * 0.8  # most games kept the same view the whole time


def test_memory_starts_empty_with_every_game_and_after_set_state():
    env = GeneralsEnv(8, seed=2, max_ticks=40, memory=True, autoreset=True)
    obs, info = env.reset()
    mover = ge.RandomLegalMover(seed=1)
    fresh = GeneralsEnv(8, seed=2, max_ticks=40, memory=True).reset()[0]
    assert (obs == fresh).all() and obs.shape[2] == ge.N_MEMORY_CHANNELS
    for t in range(45):
        obs, _, _, truncated, info = env.step(mover(info["action_mask"]))
        if t == 30:  # the running games remember their moves
            assert (obs[:, :, MEMORY["move_src_trail"]] == ge.TRAIL_MOVES).any()
        if truncated.any():
            new = obs[truncated]
            for name in ("move_src_trail", "move_dst_trail", "fog_age", "remembered_army", "army_gain", "army_loss"):
                assert (new[:, :, MEMORY[name]] == 0).all(), name
            assert (new[:, :, MEMORY["ever_seen"]] == 1 - new[:, :, ge.OBS_PLANES.index("fog")]).all()
            assert (new[:, :, MEMORY["tick"]] == 0).all()
            break
    else:
        pytest.fail("no game reached the tick cap")
    state = env.get_state()
    again = env.set_state(state["kind"], state["owner"], state["army"], state["tick"])[0]
    assert (again[:, :, MEMORY["move_src_trail"]] == 0).all() and (again[:, :, MEMORY["fog_age"]] == 0).all()


def test_classic_env_is_unchanged_by_the_memory_option():
    mover = ge.RandomLegalMover(seed=5)
    plain, memory = GeneralsEnv(16, seed=4), GeneralsEnv(16, seed=4, memory=True)
    (obs_p, info_p), (obs_m, info_m) = plain.reset(), memory.reset()
    for _ in range(50):
        assert (obs_p == obs_m[:, :, :ge.N_CHANNELS]).all()
        actions = mover(info_p["action_mask"])
        obs_p, *_, info_p = plain.step(actions)
        obs_m, *_, info_m = memory.step(actions)
    assert obs_p.shape[2] == ge.N_CHANNELS
