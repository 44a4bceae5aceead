"""Rules of generals.io against hand-built scenarios, and the fast engine against a slow,
obviously-correct reference stepper written from the rules text."""
import json
from pathlib import Path

import numpy as np
import pytest

import generals_env as ge
import gym_env
import render
import pettingzoo_env
import replays
from generals_env import (CITY, DOWN, GENERAL, LEFT, MOUNTAIN, NEUTRAL, PLAIN, RIGHT, UP,
                          GeneralsEnv, encode_action)


# ---------------------------------------------------------------------------------------------
# Scenario helpers
# ---------------------------------------------------------------------------------------------

def board(rows):
    """Build (kind, owner, army) from strings: tokens like 'A5', 'B3G', '.40C', '#', '.'.

    First char: owner (A=0, B=1, ... or '.' neutral, '#' mountain); then the army; suffix G for
    a general, C for a city."""
    H, W = len(rows), len(rows[0].split())
    kind = np.zeros((H, W), np.int8)
    owner = np.full((H, W), NEUTRAL, np.int8)
    army = np.zeros((H, W), np.int32)
    for r, line in enumerate(rows):
        for c, tok in enumerate(line.split()):
            if tok == "#":
                kind[r, c] = MOUNTAIN
                continue
            if tok[-1] in "GC":
                kind[r, c] = GENERAL if tok[-1] == "G" else CITY
                tok = tok[:-1]
            if tok[0] != ".":
                owner[r, c] = ord(tok[0]) - ord("A")
            army[r, c] = int(tok[1:] or 0)
    return kind, owner, army


def scenario(rows, tick=0, n_players=2, max_ticks=1000, autoreset=False, rules="classic"):
    kind, owner, army = board(rows)
    H, W = kind.shape
    env = GeneralsEnv(1, height=H, width=W, n_players=n_players, max_ticks=max_ticks,
                      autoreset=autoreset, seed=0, rules=rules)
    obs, info = env.set_state(kind[None], owner[None], army[None], np.array([tick]))
    return env


def move(env, r, c, d, half=False):
    return encode_action(r, c, d, half, env.width)


def step(env, *per_player):
    actions = [env.pass_action if a is None else a for a in per_player]
    return env.step(np.array([actions]))


PASS = None


# ---------------------------------------------------------------------------------------------
# Action encoding
# ---------------------------------------------------------------------------------------------

def test_action_encoding_round_trip():
    H, W = 5, 7
    seen = set()
    for r in range(H):
        for c in range(W):
            for d in range(4):
                for half in (False, True):
                    a = encode_action(r, c, d, half, W)
                    assert a == ((r * W + c) * 4 + d) * 2 + int(half)
                    assert ge.decode_action(a, H, W) == (r, c, d, half)
                    seen.add(a)
    assert seen == set(range(H * W * 8))
    assert ge.pass_action(H, W) == H * W * 8 == ge.n_actions(H, W) - 1
    assert ge.decode_action(ge.pass_action(H, W), H, W) is None
    with pytest.raises(ValueError):
        ge.decode_action(ge.n_actions(H, W), H, W)


# ---------------------------------------------------------------------------------------------
# Growth
# ---------------------------------------------------------------------------------------------

def test_untouched_general_growth_matches_formula():
    env = scenario(["A1G . . .", ". . . B1G"])
    for t in range(1, 121):
        step(env, PASS, PASS)
        assert env.army[0, 0, 0] == 1 + t // 2 + t // 50
    assert env.tick[0] == 120


def test_growth_values_at_ticks_24_and_50():
    env = scenario(["A1G . . .", ". . . B1G"])
    for _ in range(24):
        step(env, PASS, PASS)
    assert env.army[0, 0, 0] == 13
    for _ in range(26):
        step(env, PASS, PASS)
    assert env.army[0, 0, 0] == 27 and env.army[0, 1, 3] == 27


def test_recruit_on_even_ticks_only_for_generals_and_owned_cities():
    env = scenario(["A5G A3 A7C .40C", ". . . B1G"], tick=1)
    step(env, PASS, PASS)        # tick 1 -> 2: recruit
    assert env.army[0, 0].tolist() == [6, 3, 8, 40]
    step(env, PASS, PASS)        # tick 2 -> 3: nothing
    assert env.army[0, 0].tolist() == [6, 3, 8, 40]


def test_farm_every_50_ticks_on_all_owned_land_and_neutral_cities_never_grow():
    env = scenario(["A5G A3 A7C .40C", ". B0 . B1G"], tick=49)
    step(env, PASS, PASS)        # tick 49 -> 50: recruit and farm
    assert env.army[0, 0].tolist() == [7, 4, 9, 40]
    assert env.army[0, 1].tolist() == [0, 1, 0, 3]


# ---------------------------------------------------------------------------------------------
# Moves and combat
# ---------------------------------------------------------------------------------------------

def test_full_move_leaves_one():
    env = scenario(["A1G A5 .", ". . B1G"], tick=1)
    step(env, move(env, 0, 1, RIGHT), PASS)
    assert env.army[0, 0, 1] == 1 and env.army[0, 0, 2] == 4 and env.owner[0, 0, 2] == 0


def test_half_move_sends_floor_half():
    env = scenario(["A1G A5 .", ". . B1G"], tick=1)
    step(env, move(env, 0, 1, RIGHT, half=True), PASS)
    assert env.army[0, 0, 1] == 3 and env.army[0, 0, 2] == 2
    env = scenario(["A1G A2 .", ". . B1G"], tick=1)
    step(env, move(env, 0, 1, RIGHT, half=True), PASS)
    assert env.army[0, 0, 1] == 1 and env.army[0, 0, 2] == 1


def test_move_onto_own_tile_adds():
    env = scenario(["A1G A5 A3", ". . B1G"], tick=1)
    step(env, move(env, 0, 1, RIGHT), PASS)
    assert env.army[0, 0, 2] == 7 and env.army[0, 0, 1] == 1


def test_tie_leaves_defender_owning_with_zero():
    env = scenario(["A1G A5 B4", ". . B1G"], tick=1)
    step(env, move(env, 0, 1, RIGHT), PASS)
    assert env.owner[0, 0, 2] == 1 and env.army[0, 0, 2] == 0
    env = scenario(["A1G A5 .4", ". . B1G"], tick=1)
    step(env, move(env, 0, 1, RIGHT), PASS)
    assert env.owner[0, 0, 2] == NEUTRAL and env.army[0, 0, 2] == 0


def test_attack_weaker_than_defender_reduces_it():
    env = scenario(["A1G A5 B9", ". . B1G"], tick=1)
    step(env, move(env, 0, 1, RIGHT), PASS)
    assert env.owner[0, 0, 2] == 1 and env.army[0, 0, 2] == 5


def test_city_capture_then_growth():
    env = scenario(["A1G A45 .40C", ". . B1G"], tick=1)
    step(env, move(env, 0, 1, RIGHT), PASS)                  # 44 against 40 -> 4, then recruit
    assert env.owner[0, 0, 2] == 0 and env.kind[0, 0, 2] == CITY
    assert env.army[0, 0, 2] == 4 + 1
    step(env, PASS, PASS)
    step(env, PASS, PASS)
    assert env.army[0, 0, 2] == 6


def test_illegal_moves_are_counted_noops():
    env = scenario(["A1G A1 # B5", "A5 . . B1G"], tick=1)
    state = env.get_state()
    # Not your tile, a single army, off the board (left), off the board (down).
    for r, c, d in [(0, 3, LEFT), (0, 1, RIGHT), (1, 0, LEFT), (1, 0, DOWN)]:
        _, _, _, _, info = step(env, move(env, r, c, d), PASS)
        assert info["illegal"][0].tolist() == [1, 0]
    after = env.get_state()
    assert (after["owner"] == state["owner"]).all()
    changed = set(zip(*np.nonzero(after["army"][0] != state["army"][0])))
    assert changed == {(0, 0), (1, 3)}           # only the generals' growth
    _, _, _, _, info = step(env, PASS, PASS)
    assert info["illegal"][0].tolist() == [0, 0]
    env = scenario(["A1G A5 # .", ". . . B1G"], tick=1)
    _, _, _, _, info = step(env, move(env, 0, 1, RIGHT), PASS)   # into a mountain
    assert info["illegal"][0].tolist() == [1, 0] and env.army[0, 0, 1] == 5


@pytest.mark.parametrize("bad, message", [
    (np.zeros((1, 3), np.int64), "shape"),
    (np.zeros((1, 2), np.float32), "integer"),
    (np.array([[0, 10 ** 6]]), "in \\[0"),
    (np.array([[-1, 0]]), "in \\[0"),
])
def test_malformed_actions_raise(bad, message):
    env = scenario(["A1G .", ". B1G"])
    with pytest.raises(ValueError, match=message):
        env.step(bad)


# ---------------------------------------------------------------------------------------------
# Move priority
# ---------------------------------------------------------------------------------------------

CHASE = ["A1G A9 B6 .", ". . . B1G"]


def test_even_tick_player0_first_catches_the_fleeing_stack():
    env = scenario(CHASE, tick=10)
    _, _, _, _, info = step(env, move(env, 0, 1, RIGHT), move(env, 0, 2, RIGHT))
    # Player 0 moves first: 8 against 6 takes B with 2; player 1's move from B is now invalid.
    assert env.owner[0, 0, 2] == 0 and env.army[0, 0, 2] == 2
    assert env.owner[0, 0, 3] == NEUTRAL and env.army[0, 0, 3] == 0
    assert info["illegal"][0].tolist() == [0, 1]


def test_odd_tick_player1_first_escapes():
    env = scenario(CHASE, tick=11)
    _, _, _, _, info = step(env, move(env, 0, 1, RIGHT), move(env, 0, 2, RIGHT))
    # Player 1 moves first: B leaves 1 behind and moves 5 right; then 8 hit the 1 left behind.
    assert env.owner[0, 0, 3] == 1 and env.army[0, 0, 3] == 5
    assert env.owner[0, 0, 2] == 0 and env.army[0, 0, 2] == 7
    assert info["illegal"][0].tolist() == [0, 0]


def test_priority_reverses_for_more_players():
    rows = ["A9 .0 B9", ". C9 .", "A1G B1G C1G"]
    # All three attack the middle-top tile... only A and B are adjacent; C attacks from below.
    for tick, expected_owner in ((4, 2), (5, 0)):
        env = scenario(rows, tick=tick, n_players=3)
        step(env, move(env, 0, 0, RIGHT), move(env, 0, 2, LEFT), move(env, 1, 1, UP))
        # Even tick: order A, B, C: A takes it (8), B 8 ties -> 0 A-owned, C 8 takes it.
        # Odd tick: order C, B, A: C takes (8), B ties, A takes with 8.
        assert env.owner[0, 0, 1] == expected_owner and env.army[0, 0, 1] == 8


# ---------------------------------------------------------------------------------------------
# General capture and game end
# ---------------------------------------------------------------------------------------------

def test_general_capture_transfers_halved_land_and_makes_a_city():
    env = scenario(["A1G A20 B5G", ". B7 B8", "B1 .40C B9C"], tick=1)
    obs, reward, terminated, truncated, info = step(env, move(env, 0, 1, RIGHT), PASS)
    assert terminated[0] and not truncated[0]
    assert info["winner"][0] == 0 and reward[0].tolist() == [1.0, -1.0]
    assert info["episode_ticks"][0] == 2
    # The general tile keeps the surplus 19 - 5 = 14 (+1 recruit at tick 2), becomes A's city.
    assert env.kind[0, 0, 2] == CITY and env.owner[0, 0, 2] == 0 and env.army[0, 0, 2] == 15
    # B's land halved rounding up: 7->4, 8->4, 1->1, city 9->5 (+1 recruit).
    assert env.owner[0, 1].tolist() == [NEUTRAL, 0, 0]
    assert env.army[0, 1].tolist() == [0, 4, 4]
    assert env.owner[0, 2].tolist() == [0, NEUTRAL, 0]
    assert env.army[0, 2].tolist() == [1, 40, 6]
    assert env.generals[0].tolist() == [0, -1]


def test_first_mover_wins_mutual_capture():
    rows = ["A1G B9", "A9 B1G"]
    env = scenario(rows, tick=6)   # even: A first
    _, reward, terminated, _, info = step(env, move(env, 1, 0, RIGHT), move(env, 0, 1, LEFT))
    assert terminated[0] and info["winner"][0] == 0 and reward[0].tolist() == [1, -1]
    env = scenario(rows, tick=7)   # odd: B first
    _, reward, terminated, _, info = step(env, move(env, 1, 0, RIGHT), move(env, 0, 1, LEFT))
    assert terminated[0] and info["winner"][0] == 1 and reward[0].tolist() == [-1, 1]


def test_truncation_is_a_draw_and_autoreset_starts_a_new_game():
    kind, owner, army = board(["A1G . . .", ". . . B1G"])
    env = GeneralsEnv(2, height=2, width=4, max_ticks=5, seed=3)
    env.set_state(np.stack([kind] * 2), np.stack([owner] * 2), np.stack([army] * 2),
                  np.array([0, 2]))
    passes = np.full((2, 2), env.pass_action)
    for t in range(2):
        obs, reward, terminated, truncated, info = env.step(passes)
        assert not truncated.any()
    obs, reward, terminated, truncated, info = env.step(passes)
    assert truncated.tolist() == [False, True] and not terminated.any()
    assert (reward == 0).all() and info["winner"].tolist() == [-1, -1]
    assert info["episode_ticks"].tolist() == [0, 5]
    assert env.tick.tolist() == [3, 0]              # slot 1 restarted on a fresh map
    assert obs[1, 0, ge.OBS_PLANES.index("own_general")].sum() == 1


def test_without_autoreset_an_ended_game_is_frozen_and_reported_once():
    kind, owner, army = board(["A1G A9 B1G", ". . ."])
    env = GeneralsEnv(2, height=2, width=3, autoreset=False, seed=0)
    env.set_state(np.stack([kind] * 2), np.stack([owner] * 2), np.stack([army] * 2),
                  np.array([1, 1]))
    attack = encode_action(0, 1, RIGHT, False, 3)
    _, reward, terminated, _, info = env.step(np.array([[attack, env.pass_action],
                                                        [env.pass_action, env.pass_action]]))
    assert terminated.tolist() == [True, False] and reward[0].tolist() == [1, -1]
    assert info["active"].tolist() == [False, True]
    frozen = env.get_state()
    for _ in range(3):
        _, reward, terminated, truncated, info = env.step(np.full((2, 2), env.pass_action))
        assert not terminated[0] and not truncated[0] and (reward[0] == 0).all()
        assert info["winner"][0] == -1 and info["episode_ticks"][0] == 0
    after = env.get_state()
    assert after["tick"][0] == frozen["tick"][0] and (after["army"][0] == frozen["army"][0]).all()
    assert after["tick"][1] == frozen["tick"][1] + 3


def test_step_requires_reset():
    env = GeneralsEnv(1, seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((1, 2), np.int64))


def test_set_state_validation():
    env = GeneralsEnv(1, height=2, width=2, seed=0)
    kind, owner, army = board(["A1G .", ". B1G"])
    with pytest.raises(ValueError, match="shape"):
        env.set_state(kind, owner[None], army[None], np.array([0]))
    bad = kind.copy()
    bad[0, 1] = MOUNTAIN
    army2 = army.copy()
    army2[0, 1] = 3
    with pytest.raises(ValueError, match="mountain"):
        env.set_state(bad[None], owner[None], army2[None], np.array([0]))
    two = kind.copy()
    two[0, 1] = GENERAL
    own2 = owner.copy()
    own2[0, 1] = 0
    with pytest.raises(ValueError, match="more than one GENERAL"):
        env.set_state(two[None], own2[None], army[None], np.array([0]))


def test_move_resolver_lands_an_attack_before_the_attacked_tile_moves_away():
    """Tick 11 (odd: P1 first under the classic order). P0's 9 on A attack P1's 6 on B while B
    moves right. Classic: B leaves first (5 go, 1 stays), and 8 take B with 7. Move resolver:
    the larger army goes first and B waits for the move that attacks it, so 8 meet all 6 and take
    B with 2; B's move finds its tile lost and does nothing."""
    rows = ["A9 B6 . .", "A1G # # B1G"]
    for rules, expected in (("classic", [[1, 7, 5, 0], [2, 0, 0, 2]]), ("v15", [[1, 2, 0, 0], [2, 0, 0, 2]])):
        env = scenario(rows, tick=11, rules=rules)
        _, _, _, _, info = step(env, move(env, 0, 0, RIGHT), move(env, 0, 1, RIGHT))
        assert env.army[0].tolist() == expected, rules
        assert info["illegal"][0].tolist() == ([0, 0] if rules == "classic" else [0, 1])
    with pytest.raises(ValueError, match="rules must be one of classic, v15"):
        GeneralsEnv(1, rules="v16")


def test_move_resolver_orders_defence_first_and_general_attacks_last():
    """Tick 10 (even: P0 first under the classic order). P0's 11 attack P1's general (2) while P1
    brings 8 from its 9 to it. Classic: 10 > 2 take the general before the help arrives. Move
    resolver: the defensive move goes first (10 on the general), and 10 against 10 is a tie that
    leaves the general P1's with 0."""
    rows = ["A11 B2G B9 .", "A1G # # ."]
    classic = scenario(rows, tick=10)
    step(classic, move(classic, 0, 0, RIGHT), move(classic, 0, 2, LEFT))
    assert classic.generals[0, 1] == -1 and classic.owner[0, 0].tolist() == [0, 0, 0, -1]
    resolver = scenario(rows, tick=10, rules="v15")
    step(resolver, move(resolver, 0, 0, RIGHT), move(resolver, 0, 2, LEFT))
    assert resolver.generals[0, 1] == 1 and resolver.owner[0, 0].tolist() == [0, 1, 1, -1]
    assert resolver.army[0, 0].tolist() == [1, 0, 1, 0]


def test_move_resolver_breaks_a_cycle_at_its_first_move_and_runs_every_other():
    """Four moves around a 2x2 square (A right onto B, B down onto C, C left onto D, D up onto A)
    all wait for one another: the resolver runs the first in sorted order (B's 9, a half move:
    4 onto C's 8), then the first that waits for nothing: C (3 onto D's 3, a tie), then D, now
    free, before A: D's tile holds 0 and does nothing; then A (4 onto B's 5). Sorted order alone
    would run A before D."""
    env = scenario(["A5 B9 A1G B1G", "D3 C8 C1G D1G"], tick=10, n_players=4, rules="v15")
    _, _, _, _, info = step(env, move(env, 0, 0, RIGHT), move(env, 0, 1, DOWN, half=True),
                            move(env, 1, 1, LEFT), move(env, 1, 0, UP))
    assert env.owner[0, :, :2].tolist() == [[0, 1], [3, 2]]
    assert env.army[0, :, :2].tolist() == [[1, 1], [0, 1]]
    assert info["illegal"][0].tolist() == [0, 0, 0, 1]


def events(info):
    return info["events"][0][info["events"][0, :, 0] >= 0].tolist()


def test_mutual_general_attacks_trade_generals_under_the_move_resolver():
    """Tick 6. A's 9 attack B's general (1) while B's 9 attack A's (1): each would capture, so
    they trade (rules 6.3). The two source tiles keep their 1; every other tile of each goes to
    the other halved rounding up (the city too); each general goes to the other with 8 - 1."""
    rows = ["A1G B9 B6", "A9 B1G .", "A5 . B3C"]
    env = scenario(rows, tick=6, rules="v15")
    _, reward, terminated, truncated, info = step(env, move(env, 1, 0, RIGHT), move(env, 0, 1, LEFT))
    assert not terminated[0] and not truncated[0] and reward[0].tolist() == [0, 0]
    assert events(info) == [[ge.TRADE, 0, 1]] and info["illegal"][0].tolist() == [0, 0]
    assert env.owner[0].tolist() == [[1, 0, 0], [1, 0, NEUTRAL], [1, NEUTRAL, 0]]
    assert env.army[0].tolist() == [[7, 1, 3], [1, 7, 0], [3, 0, 2]]
    assert env.kind[0, 0, 0] == env.kind[0, 1, 1] == GENERAL and env.kind[0, 2, 2] == CITY
    assert env.generals[0].tolist() == [4, 0]
    # The game goes on: at the next recruit tick (8) both generals and the city grow for their new owners.
    _, reward, terminated, _, info = step(env, PASS, PASS)
    assert not terminated[0] and (env.army[0, 0, 0], env.army[0, 1, 1], env.army[0, 2, 2]) == (8, 8, 3)
    # Under the classic order the first mover (A, tick 6) captures instead.
    classic = scenario(rows, tick=6)
    _, reward, terminated, _, info = step(classic, move(classic, 1, 0, RIGHT), move(classic, 0, 1, LEFT))
    assert terminated[0] and reward[0].tolist() == [1, -1] and events(info) == [[ge.CAPTURE, 0, 1]]


def test_trade_between_adjacent_generals_counts_the_reserve_as_defence():
    """Both attack from their own general: A a full move (8 go, 1 stays), B a half move (4 go,
    5 stay). Each general defends with what stays on it: 8 > 5 and 4 > 1, so they trade, and each
    general goes over with the surplus, 3."""
    env = scenario(["A9G B9G", "# #"], tick=4, rules="v15")
    _, reward, _, _, info = step(env, move(env, 0, 0, RIGHT), move(env, 0, 1, LEFT, half=True))
    assert events(info) == [[ge.TRADE, 0, 1]] and reward[0].tolist() == [0, 0]
    assert env.owner[0, 0].tolist() == [1, 0] and env.army[0, 0].tolist() == [3, 3]
    assert env.generals[0].tolist() == [1, 0]


def test_no_trade_when_one_attack_falls_short():
    """A's 2 cannot take B's general (5); B's 8 take A's (1). The larger army moves first, B
    captures, and A's move then finds its tile B's."""
    env = scenario(["A1G B9", "A3 B5G"], tick=6, rules="v15")
    _, reward, terminated, _, info = step(env, move(env, 1, 0, RIGHT), move(env, 0, 1, LEFT))
    assert terminated[0] and info["winner"][0] == 1 and reward[0].tolist() == [-1, 1]
    assert events(info) == [[ge.CAPTURE, 1, 0]] and info["illegal"][0].tolist() == [1, 0]


@pytest.mark.parametrize("rules", ge.RULES)
def test_capture_chains_within_one_tick(rules):
    """Tick 10 (even: players in index order under the classic order). A's 12 take B's general;
    D's 9 take A's; C's 6 take D's. Each captured captor's land, with what it had just won, goes
    on to its own captor, halved again. The move resolver orders them by army (12, 9, 6), the
    classic order by player (A, C, D): C then captures D before D captures A, so A survives."""
    env = scenario(["B1G A12 A1G D9", "C1G . C6 D1G"], tick=10, n_players=4, rules=rules)
    _, reward, terminated, _, info = step(env, move(env, 0, 1, LEFT), PASS, move(env, 1, 2, RIGHT),
                                          move(env, 0, 3, LEFT))
    if rules == "v15":
        assert events(info) == [[ge.CAPTURE, 0, 1], [ge.CAPTURE, 3, 0], [ge.CAPTURE, 2, 3]]
        assert terminated[0] and info["winner"][0] == 2 and reward[0].tolist() == [-1, -1, 1, -1]
        # B's general: A's city with 11, halved to D (6), halved to C (3); A's general: D's city
        # with 7, halved to C (4).
        assert env.owner[0, 0].tolist() == [2, 2, 2, 2] and env.army[0, 0].tolist() == [3, 1, 4, 1]
    else:
        assert events(info) == [[ge.CAPTURE, 0, 1], [ge.CAPTURE, 2, 3]]
        assert not terminated[0] and reward[0].tolist() == [0, -1, 0, -1]
        assert env.owner[0, 0].tolist() == [0, 0, 0, 2]


def test_a_captured_player_s_later_move_does_nothing():
    """The other order of a chain: D's 15 move first and take A's general; A's 12, which would
    have taken B's, now stand on D's tile, so A's move does nothing and B lives."""
    env = scenario(["B1G A12 A1G D15", "C1G . . ."], tick=10, n_players=4, rules="v15")
    _, reward, terminated, _, info = step(env, move(env, 0, 1, LEFT), PASS, PASS, move(env, 0, 3, LEFT))
    assert events(info) == [[ge.CAPTURE, 3, 0]] and info["illegal"][0].tolist() == [1, 0, 0, 0]
    assert reward[0].tolist() == [-1, 0, 0, 0] and env.generals[0].tolist() == [-1, 0, 4, -1]
    assert env.owner[0, 0].tolist() == [1, 3, 3, 3] and env.army[0, 0, 1] == 6


# ---------------------------------------------------------------------------------------------
# Reference stepper: one game, plain Python, written from the rules text
# ---------------------------------------------------------------------------------------------

def reference_step(kind, owner, army, tick, actions, max_ticks, rules="classic", events=None):
    """Returns new (kind, owner, army, tick), reward list, terminated, truncated, winner; appends
    the tick's general captures ("capture", captor, victim) and trades ("trade", a, b) to events."""
    kind, owner, army = kind.copy(), owner.copy(), army.copy()
    events = [] if events is None else events
    H, W = kind.shape
    P = len(actions)
    alive = [bool(((kind == GENERAL) & (owner == p)).any()) for p in range(P)]
    reward = [0.0] * P
    order = list(range(P)) if tick % 2 == 0 else list(reversed(range(P)))

    def target(p):
        """((r, c), (rr, cc), half) of p's move if it is valid on the board as it is now."""
        decoded = ge.decode_action(actions[p], H, W)
        if decoded is None:
            return None
        r, c, d, half = decoded
        rr, cc = r + [-1, 0, 1, 0][d], c + [0, 1, 0, -1][d]
        if not (0 <= rr < H and 0 <= cc < W) or kind[rr, cc] == MOUNTAIN:
            return None
        if owner[r, c] != p or army[r, c] < 2:
            return None
        return (r, c), (rr, cc), half

    def carry_out(p, start, end, half):
        (r, c), (rr, cc) = start, end
        a = army[r, c]
        sent = a // 2 if half else a - 1
        army[r, c] = a - sent
        if owner[rr, cc] == p:
            army[rr, cc] += sent
        elif sent > army[rr, cc]:
            victim = owner[rr, cc]
            was_general = kind[rr, cc] == GENERAL
            army[rr, cc] = sent - army[rr, cc]
            owner[rr, cc] = p
            if was_general:
                kind[rr, cc] = CITY
                for i in range(H):
                    for j in range(W):
                        if owner[i, j] == victim:
                            owner[i, j] = p
                            army[i, j] = (army[i, j] + 1) // 2
                alive[victim] = False
                reward[victim] = -1.0
                events.append(("capture", p, int(victim)))
        else:
            army[rr, cc] -= sent

    def general_of(q):
        tiles = np.argwhere((kind == GENERAL) & (owner == q))
        return tuple(tiles[0]) if len(tiles) else None

    def sent_and_reserve(start, half):
        reserve = -(-army[start] // 2) if half else 1
        return army[start] - reserve, reserve

    def trade(move_a, move_b):
        """Rules 6.3: returns whether the two moves trade generals, and if so carries it out."""
        (a, start_a, end_a, half_a, _), (b, start_b, end_b, half_b, _) = move_a, move_b
        g_a, g_b = general_of(a), general_of(b)
        if end_a != g_b or end_b != g_a or owner[start_b] != b or army[start_b] < 2:
            return False
        sent_a, reserve_a = sent_and_reserve(start_a, half_a)
        sent_b, reserve_b = sent_and_reserve(start_b, half_b)
        defends_b = reserve_b if start_b == g_b else army[g_b]
        defends_a = reserve_a if start_a == g_a else army[g_a]
        if not (sent_a > defends_b and sent_b > defends_a):
            return False
        for start, reserve in ((start_a, reserve_a), (start_b, reserve_b)):
            if start not in (g_a, g_b):
                army[start] = reserve
        for i in range(H):
            for j in range(W):
                if (i, j) not in (g_a, g_b) and owner[i, j] in (a, b):
                    owner[i, j] = b if owner[i, j] == a else a
                    army[i, j] = (army[i, j] + 1) // 2
        owner[g_a], army[g_a] = b, max(0, sent_b - defends_a)
        owner[g_b], army[g_b] = a, max(0, sent_a - defends_b)
        events.append(("trade", a, b))
        return True

    if rules == "classic":
        for p in order:
            move = target(p)
            if move is not None:
                carry_out(p, *move)
    else:  # the move resolver (rules section 6.2), every key read on the start-of-tick board
        kept = [(p, *target(p), k) for k, p in enumerate(order) if alive[p] and target(p) is not None]

        def is_general(tile):
            return kind[tile] == GENERAL and owner[tile] >= 0

        kept.sort(key=lambda m: (owner[m[2]] != m[0], is_general(m[2]), -army[m[1]], m[4]))
        remaining, execution = list(kept), []
        while remaining:
            free = [x for x in remaining
                    if not any(y is not x and y[2] == x[1] and y[1] != x[2] for y in remaining)]
            pick = free[0] if free else remaining[0]
            execution.append(pick)
            remaining.remove(pick)
        used = set()   # the second move of a trade
        for x, (p, start, end, half, _) in enumerate(execution):
            if x in used or owner[start] != p or army[start] < 2:
                continue
            victim = owner[end]
            if victim >= 0 and victim != p and end == general_of(victim):
                partner = next((y for y in range(x + 1, len(execution))
                                if y not in used and execution[y][0] == victim), None)
                if partner is not None and trade(execution[x], execution[partner]):
                    used.add(partner)
                    continue
            carry_out(p, start, end, half)
    tick += 1
    for i in range(H):
        for j in range(W):
            if owner[i, j] >= 0:
                if tick % 2 == 0 and kind[i, j] in (CITY, GENERAL):
                    army[i, j] += 1
                if tick % 50 == 0:
                    army[i, j] += 1
    n_alive = sum(alive)
    winner = alive.index(True) if n_alive == 1 else -1
    if winner >= 0:
        reward[winner] = 1.0
    return kind, owner, army, tick, reward, n_alive <= 1, n_alive > 1 and tick >= max_ticks, winner


def reference_view(kind, owner, army, tick, p, P):
    """The player's observation planes (C, H, W) and action mask, tile by tile."""
    H, W = kind.shape
    vis = np.zeros((H, W), bool)
    for i in range(H):
        for j in range(W):
            if owner[i, j] == p:
                vis[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2] = True
    planes = {name: np.zeros((H, W), np.int64) for name in ge.OBS_PLANES}
    mask = np.zeros(H * W * 8 + 1, bool)
    mask[-1] = True
    totals = [int(army[owner == q].sum()) for q in range(P)]
    lands = [int((owner == q).sum()) for q in range(P)]
    for i in range(H):
        for j in range(W):
            k, o, a, v = kind[i, j], owner[i, j], army[i, j], vis[i, j]
            enemy = v and o >= 0 and o != p
            planes["own_army"][i, j] = a if o == p else 0
            planes["enemy_army"][i, j] = a if enemy else 0
            planes["neutral_army"][i, j] = a if v and o < 0 else 0
            planes["own"][i, j] = o == p
            planes["enemy"][i, j] = enemy
            planes["neutral"][i, j] = v and o < 0 and k != MOUNTAIN
            planes["mountain"][i, j] = v and k == MOUNTAIN
            planes["city"][i, j] = v and k == CITY
            planes["fog_obstacle"][i, j] = not v and k in (MOUNTAIN, CITY)
            planes["fog"][i, j] = not v
            planes["own_general"][i, j] = k == GENERAL and o == p
            planes["enemy_general"][i, j] = v and k == GENERAL and o != p
            planes["own_total_army"][i, j] = totals[p]
            planes["enemy_total_army"][i, j] = sum(totals) - totals[p]
            planes["own_land"][i, j] = lands[p]
            planes["enemy_land"][i, j] = sum(lands) - lands[p]
            planes["tick_phase"][i, j] = tick % 50
            planes["moves_first"][i, j] = p == (0 if tick % 2 == 0 else P - 1)
            if o == p and a >= 2:
                for d in range(4):
                    ii, jj = i + [-1, 0, 1, 0][d], j + [0, 1, 0, -1][d]
                    if 0 <= ii < H and 0 <= jj < W and kind[ii, jj] != MOUNTAIN:
                        mask[((i * W + j) * 4 + d) * 2:((i * W + j) * 4 + d) * 2 + 2] = True
    return np.stack([planes[name] for name in ge.OBS_PLANES]), mask


def random_state(n_envs, side, n_players, rng):
    """Crowded random boards: every player near every other, big armies, owned cities."""
    N = side * side
    kind = np.where(rng.random((n_envs, N)) < 0.15, MOUNTAIN,
                    np.where(rng.random((n_envs, N)) < 0.12, CITY, PLAIN)).astype(np.int8)
    owner = rng.integers(-1, n_players, size=(n_envs, N)).astype(np.int8)
    army = rng.integers(0, 13, size=(n_envs, N)).astype(np.int32)
    for e in range(n_envs):
        tiles = rng.choice(N, n_players, replace=False)
        kind[e, tiles] = GENERAL
        owner[e, tiles] = np.arange(n_players)
    owner[kind == MOUNTAIN] = NEUTRAL
    army[kind == MOUNTAIN] = 0
    tick = rng.integers(0, 200, size=n_envs).astype(np.int32)
    shape = (n_envs, side, side)
    return kind.reshape(shape), owner.reshape(shape), army.reshape(shape), tick


def random_actions(env, mask, rng, onto_generals=0.0):
    """(n_envs, n_players) actions: mostly legal moves, some illegal ones and passes; with
    probability onto_generals, a legal move onto another player's general where there is one."""
    n_envs, n_players = mask.shape[:2]
    general = np.zeros((n_envs, env.n_tiles), bool)
    general[:] = (env._kind == GENERAL) & (env._owner >= 0)
    actions = np.empty((n_envs, n_players), np.int64)
    for e in range(n_envs):
        for p in range(n_players):
            legal = np.flatnonzero(mask[e, p, :-1])
            if onto_generals and len(legal) and rng.random() < onto_generals:
                start, direction = legal // 8, (legal // 2) % 4
                end = ((start // env.width + ge.DIRECTION_ROW[direction]) * env.width
                       + start % env.width + ge.DIRECTION_COL[direction])
                attacks = legal[general[e, end] & (env._owner[e, end] != p)]
                if len(attacks):
                    actions[e, p] = rng.choice(attacks)
                    continue
            pool = legal if len(legal) and rng.random() < 0.9 else np.arange(env.n_actions)
            actions[e, p] = rng.choice(pool) if rng.random() < 0.95 else env.pass_action
    return actions


def engine_events(info, e):
    return [("capture" if what == ge.CAPTURE else "trade", a, b) for what, a, b in info["events"][e].tolist()
            if what >= 0]


@pytest.mark.parametrize("rules", ge.RULES)
@pytest.mark.parametrize("n_players, side", [(2, 4), (2, 6), (3, 5), (4, 6), (8, 7),
                                             pytest.param(16, 9, marks=pytest.mark.slow)])
def test_fast_engine_matches_reference_on_random_trajectories(n_players, side, rules):
    """Thousands of random ticks (mostly legal moves, some illegal ones) from crowded random
    boards where captures, ties, city fights and general kills happen often; under both move
    orders."""
    outcomes = compare_with_reference(n_players, side, rules, seed=n_players * 100 + side)
    assert outcomes["kills"] > 0   # the comparison covered general captures
    assert n_players > 2 or outcomes["terminated"] > 0


@pytest.mark.parametrize("n_players, side", [(2, 4), (3, 5), (8, 7), pytest.param(16, 9, marks=pytest.mark.slow)])
def test_trades_and_capture_chains_match_reference(n_players, side):
    """The move resolver on boards where players mostly attack each other's generals: general
    trades (rules 6.3) and, from 3 players, several captures in one tick, one captor captured later
    in the tick."""
    outcomes = compare_with_reference(n_players, side, "v15", seed=n_players * 7 + side, onto_generals=0.8,
                                      n_ticks=90)
    assert outcomes["trades"] > 0 and (n_players == 2 or outcomes["chains"] > 0), outcomes


def compare_with_reference(n_players, side, rules, seed, onto_generals=0.0, n_ticks=60):
    """Steps 16 random games with the engine and the reference stepper side by side, checking
    every reward, ending, event, board and observation; returns counts of what happened."""
    n_envs, max_ticks = 16, 230
    env = GeneralsEnv(n_envs, height=side, width=side, n_players=n_players,
                      max_ticks=max_ticks, seed=side * 10 + n_players, autoreset=True, rules=rules)
    rng = np.random.default_rng(seed)
    outcomes = {"terminated": 0, "truncated": 0, "kills": 0, "trades": 0, "chains": 0}
    for t in range(n_ticks):
        if t % 20 == 0:
            obs, info = env.set_state(*random_state(n_envs, side, n_players, rng))
        actions = random_actions(env, info["action_mask"], rng, onto_generals)
        before = env.get_state()
        obs, reward, terminated, truncated, info = env.step(actions)
        after = env.get_state()
        for e in range(n_envs):
            ref_events = []
            kind, owner, army, tick, ref_reward, ref_term, ref_trunc, ref_winner = reference_step(
                before["kind"][e], before["owner"][e], before["army"][e], int(before["tick"][e]),
                actions[e].tolist(), max_ticks, rules, ref_events)
            assert reward[e].tolist() == ref_reward
            assert (terminated[e], truncated[e], info["winner"][e]) == (ref_term, ref_trunc,
                                                                        ref_winner)
            assert engine_events(info, e) == ref_events
            outcomes["kills"] += ref_reward.count(-1.0)
            outcomes["trades"] += sum(event[0] == "trade" for event in ref_events)
            captors = [a for what, a, _ in ref_events if what == "capture"]
            victims = [b for what, _, b in ref_events if what == "capture"]
            outcomes["chains"] += any(victim in captors[:k] for k, victim in enumerate(victims))
            if ref_term or ref_trunc:
                outcomes["terminated" if ref_term else "truncated"] += 1
                assert after["tick"][e] == 0
            else:
                assert (after["kind"][e] == kind).all() and (after["owner"][e] == owner).all()
                assert (after["army"][e] == army).all() and after["tick"][e] == tick
            for p in range(n_players):
                ref_obs, ref_mask = reference_view(after["kind"][e], after["owner"][e],
                                                   after["army"][e], int(after["tick"][e]), p,
                                                   n_players)
                assert (obs[e, p] == ref_obs).all(), (e, p, t)
                assert (info["action_mask"][e, p] == ref_mask).all()
    return outcomes


# ---------------------------------------------------------------------------------------------
# Fog of war
# ---------------------------------------------------------------------------------------------

def test_api_view_encoding():
    env = scenario(["A3G A2 . .45C", ". .40C # .", "# . B4 B1G"])
    view = env.api_view(0, 0)
    assert view["width"] == 4 and view["height"] == 3 and view["turn"] == 0
    assert view["terrain"] == [0, 0, -1, -4,      # a fogged city looks like a fogged mountain
                               -1, -1, -2, -3,
                               -4, -3, -3, -3]    # B's general in fog looks like plain fog
    assert view["armies"] == [3, 2, 0, 0, 0, 40, 0, 0, 0, 0, 0, 0]
    assert view["cities"] == [5]
    assert view["generals"] == [0, -1]
    view1 = env.api_view(0, 1)
    assert view1["terrain"] == [-3, -3, -3, -4,
                                -3, -1, -2, -1,
                                -4, -1, 1, 1]
    assert view1["armies"] == [0, 0, 0, 0, 0, 40, 0, 0, 0, 0, 4, 1]
    assert view1["cities"] == [5] and view1["generals"] == [-1, 11]
    assert [(s["total"], s["tiles"]) for s in view1["scores"]] == [(5, 2), (5, 2)]


def _api_view_reference(env, e, p):
    """The bot-API view of seat p in game e, in plain numpy from the state (the encoding above)."""
    state = env.get_state()
    kind, owner, army = (state[k][e].reshape(-1) for k in ("kind", "owner", "army"))
    own = (owner == p).reshape(env.height, env.width)
    padded = np.pad(own, 1)
    visible = np.zeros_like(own)
    for dr in (0, 1, 2):
        for dc in (0, 1, 2):
            visible |= padded[dr:dr + env.height, dc:dc + env.width]
    visible = visible.reshape(-1)
    terrain = np.where(visible, np.where(owner >= 0, owner, np.where(kind == MOUNTAIN, -2, -1)),
                       np.where((kind == MOUNTAIN) | (kind == CITY), -4, -3))
    generals = [int(np.flatnonzero((kind == GENERAL) & (owner == q))[0])
                if ((kind == GENERAL) & (owner == q) & visible).any() else -1 for q in range(env.n_players)]
    return terrain.tolist(), np.where(visible, army, 0).tolist(), np.flatnonzero(visible & (kind == CITY)).tolist(), generals


def test_batched_api_views_match_a_numpy_reference_on_played_games():
    env = GeneralsEnv(6, n_players=3, seed=5)
    obs, info = env.reset()
    mover = ge.RandomLegalMover(2)
    for t in range(120):
        obs, _, _, _, info = env.step(mover(info["action_mask"]))
        if t % 30 != 29:
            continue
        for seat in range(3):
            players = (np.arange(env.n_envs) + seat) % 3
            views = env.api_views(players)
            for e in range(env.n_envs):
                expected = _api_view_reference(env, e, players[e])
                got = (views["terrain"][e].tolist(), views["armies"][e].tolist(),
                       np.flatnonzero(views["city"][e]).tolist(), views["generals"][e].tolist())
                assert got == expected
                single = env.api_view(e, int(players[e]))
                assert (single["terrain"], single["armies"], single["cities"], single["generals"]) == expected
    with pytest.raises(ValueError, match="players must be"):
        env.api_views(np.zeros(5, dtype=int))
    with pytest.raises(ValueError, match="players must be"):
        env.api_views(np.full(6, 3))


def _perturb_hidden(state, env_index, player, n_players, rng):
    """Change what `player` cannot see in game env_index, keeping public totals equal."""
    kind, owner, army = (state[k][env_index].copy() for k in ("kind", "owner", "army"))
    H, W = kind.shape
    vis = np.zeros((H, W), bool)
    for i, j in zip(*np.nonzero(owner == player)):
        vis[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2] = True
    hidden = ~vis
    # Hidden neutral armies and mountain <-> neutral city swaps: not in any public number.
    neutral_plain = hidden & (owner == NEUTRAL) & (kind == PLAIN)
    army[neutral_plain] = rng.integers(0, 5, size=neutral_plain.sum())
    swap = hidden & (owner == NEUTRAL) & ((kind == MOUNTAIN) | (kind == CITY))
    flip = swap & (rng.random((H, W)) < 0.5)
    to_city = flip & (kind == MOUNTAIN)
    to_mountain = flip & (kind == CITY)
    kind[to_city], army[to_city] = CITY, 45
    kind[to_mountain], army[to_mountain] = MOUNTAIN, 0
    # Move army between two hidden tiles of the same opponent (totals preserved).
    for q in range(n_players):
        if q == player:
            continue
        tiles = np.argwhere(hidden & (owner == q) & (kind != GENERAL))
        if len(tiles) >= 2:
            (a, b), (c, d) = tiles[rng.choice(len(tiles), 2, replace=False)]
            amount = army[a, b]
            army[a, b] -= amount
            army[c, d] += amount
    return kind, owner, army


def test_observation_ignores_everything_outside_vision():
    env = GeneralsEnv(8, seed=11)
    obs, info = env.reset()
    mover = ge.RandomLegalMover(1)
    rng = np.random.default_rng(0)
    checked = 0
    for t in range(60):
        obs, _, _, _, info = env.step(mover(info["action_mask"]))
        if t % 10:
            continue
        state = env.get_state()
        for e in range(env.n_envs):
            for p in range(2):
                kind, owner, army = _perturb_hidden(state, e, p, 2, rng)
                other = GeneralsEnv(1, seed=0)
                obs2, info2 = other.set_state(kind[None], owner[None], army[None],
                                              state["tick"][e:e + 1])
                assert (obs2[0, p] == obs[e, p]).all()
                assert (info2["action_mask"][0, p] == info["action_mask"][e, p]).all()
                assert other.api_view(0, p) == env.api_view(e, p)
                checked += 1
    assert checked == 6 * 8 * 2


# ---------------------------------------------------------------------------------------------
# Determinism and maps
# ---------------------------------------------------------------------------------------------

def _trajectory(seed):
    env = GeneralsEnv(4, seed=seed, max_ticks=60)
    mover = ge.RandomLegalMover(seed)
    obs, info = env.reset()
    states = [obs.copy()]
    for _ in range(130):   # crosses autoresets
        obs, reward, _, _, info = env.step(mover(info["action_mask"]))
        states.append(obs.copy())
    return np.stack(states)


def test_same_seed_same_trajectory():
    a, b = _trajectory(5), _trajectory(5)
    assert (a == b).all()
    assert not (a == _trajectory(6)).all()


def _connected(kind, g0, g1, W):
    H = kind.size // W
    seen, stack = {g0}, [g0]
    while stack:
        i = stack.pop()
        r, c = divmod(i, W)
        for rr, cc in ((r - 1, c), (r, c + 1), (r + 1, c), (r, c - 1)):
            j = rr * W + cc
            if 0 <= rr < H and 0 <= cc < W and j not in seen and kind[j] in (PLAIN, GENERAL):
                seen.add(j)
                stack.append(j)
    return g1 in seen


@pytest.mark.parametrize("preset", [None, "1v1"])
def test_map_generator_properties(preset):
    sizes, distances = set(), []
    for seed in range(40):
        env = GeneralsEnv(8, seed=seed, preset=preset)
        env.reset()
        H, W = env.height, env.width
        sizes.add((H, W))
        spec = env.map_spec
        kind, owner, army = env._kind, env._owner, env._army
        for e in range(8):
            mountains = (kind[e] == MOUNTAIN).mean()
            lo, hi = spec.mountain_fraction
            assert lo - 0.5 / (H * W) <= mountains <= hi + 0.5 / (H * W)
            cities = np.flatnonzero(kind[e] == CITY)
            if preset == "1v1":
                assert len(cities) in (10, 11)
            else:
                assert 4 <= len(cities) <= 6
            assert ((army[e, cities] >= 40) & (army[e, cities] <= 50)).all()
            assert (owner[e, cities] == NEUTRAL).all()
            g0, g1 = env.generals[e]
            assert army[e, g0] == army[e, g1] == 1 and owner[e, g0] == 0 and owner[e, g1] == 1
            assert (owner[e] >= 0).sum() == 2 and (army[e] > 0).sum() == 2 + len(cities)
            d = abs(g0 // W - g1 // W) + abs(g0 % W - g1 % W)
            assert d >= spec.min_general_distance
            distances.append(d)
            assert _connected(kind[e], g0, g1, W)
    if preset == "1v1":
        assert all(18 <= s <= 23 for hw in sizes for s in hw) and len(sizes) > 5
        assert min(distances) >= 15
    else:
        assert sizes == {(12, 12)} and min(distances) >= 9


def test_tiny_boards_and_many_players_construct():
    for side, players in ((3, 2), (4, 4), (6, 8)):
        env = GeneralsEnv(2, height=side, width=side, n_players=players, seed=1)
        obs, info = env.reset()
        assert obs.shape == (2, players, ge.N_CHANNELS, side, side)
        assert (env.generals >= 0).all()


def test_unknown_preset_raises():
    with pytest.raises(ValueError, match="preset"):
        GeneralsEnv(1, preset="2v2")


# ---------------------------------------------------------------------------------------------
# Gymnasium wrapper and rendering
# ---------------------------------------------------------------------------------------------

def test_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env
    env = gym_env.GeneralsGymEnv(height=6, width=6, max_ticks=50)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    mover = np.random.default_rng(0)
    total = 0
    for _ in range(60):
        legal = np.flatnonzero(info["action_mask"])
        obs, reward, terminated, truncated, info = env.step(int(mover.choice(legal)))
        total += 1
        if terminated or truncated:
            break
    assert truncated or terminated


def test_gymnasium_samples_with_the_info_mask_and_only_legal_actions():
    env = gym_env.GeneralsGymEnv(height=6, width=6, max_ticks=50)
    obs, info = env.reset(seed=4)
    assert info["action_mask"].dtype == np.int8 and env.action_masks().dtype == bool
    env.action_space.seed(0)
    for _ in range(30):
        action = env.action_space.sample(mask=info["action_mask"])
        assert info["action_mask"][action] == 1 and env.action_masks()[action]
        obs, reward, terminated, truncated, info = env.step(action)
        assert info["action_mask"].dtype == np.int8
        if terminated or truncated:
            break


def test_gymnasium_make_by_id_and_the_checker_is_clean(tmp_path):
    """In a fresh interpreter: gymnasium first, then the id names gym_env; check_env with its
    render check, every warning an error."""
    import subprocess
    import sys
    script = ("import warnings; warnings.simplefilter('error')\n"
              "import gymnasium\n"
              "from gymnasium.utils.env_checker import check_env\n"
              "env = gymnasium.make('gym_env:Generals-v0', height=6, width=6, max_ticks=50, "
              "render_mode='rgb_array')\n"
              "check_env(env.unwrapped)\n"
              "print(env.spec.id, env.reset(seed=1)[0].shape, env.render().shape)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                          cwd=Path(ge.__file__).parent)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split()[:4] == ["Generals-v0", "(18,", "6,", "6)"]


@pytest.mark.parametrize("n_players, rules", [(2, "classic"), (3, "v15")])
def test_pettingzoo_parallel_api(n_players, rules):
    from pettingzoo.test import parallel_api_test
    env = pettingzoo_env.GeneralsParallelEnv(n_players=n_players, height=7, width=7, max_ticks=300, rules=rules,
                                 render_mode="rgb_array")
    parallel_api_test(env, num_cycles=400)
    observations, infos = env.reset(seed=4)
    assert env.agents == [f"player_{p}" for p in range(n_players)]
    assert env.render().ndim == 3 and env.state().shape == (3, 7, 7)
    for agent, observation in observations.items():
        assert env.observation_space(agent).contains(observation)
        assert observation["action_mask"][-1] == 1   # the pass
    # The masks are the engine's: a masked-out move is refused, a legal one is carried out.
    for _ in range(2):   # every general grows to 2 by tick 2
        observations, _, _, _, _ = env.step({})
    mask = observations["player_0"]["action_mask"][:-1]
    _, _, _, _, infos = env.step({"player_0": int(np.flatnonzero(mask == 0)[0])})
    assert infos["player_0"]["illegal"] is True
    _, _, _, _, infos = env.step({"player_0": int(np.flatnonzero(mask)[0])})
    assert infos["player_0"]["illegal"] is False
    with pytest.raises(ValueError, match="'player_9' is not playing"):
        env.step({"player_9": 0})


def test_pettingzoo_players_leave_when_their_general_falls():
    """Three players; A takes B's general: B gets -1 and is terminated, the others play on."""
    env = pettingzoo_env.GeneralsParallelEnv(n_players=3, height=2, width=3, max_ticks=100)
    env.reset(seed=0)
    kind, owner, army = board(["A1G A9 B1G", "C1G . ."])
    env.env.set_state(kind[None], owner[None], army[None], np.array([2]))
    _, rewards, terminations, truncations, _ = env.step({"player_0": encode_action(0, 1, RIGHT, False, 3)})
    assert rewards == {"player_0": 0.0, "player_1": -1.0, "player_2": 0.0}
    assert terminations == {"player_0": False, "player_1": True, "player_2": False}
    assert env.agents == ["player_0", "player_2"]


def test_gymnasium_env_with_memory_planes_and_action_masks():
    from gymnasium.utils.env_checker import check_env
    env = gym_env.GeneralsGymEnv(height=6, width=6, max_ticks=50, memory=True)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == (ge.N_MEMORY_CHANNELS, 6, 6) and env.observation_space.contains(obs)
    np.testing.assert_array_equal(env.action_masks(), info["action_mask"])
    obs, _, _, _, info = env.step(int(np.flatnonzero(info["action_mask"])[0]))
    np.testing.assert_array_equal(env.action_masks(), info["action_mask"])


def test_render_smoke(tmp_path):
    env = GeneralsEnv(1, seed=0)
    env.reset()
    text = env.render(0)
    assert text.count("\n") == 12 and "G" in text
    fogged = env.render(0, player=0)
    assert "?" in fogged and "%" in fogged
    image = env.render_rgb(0, player=1)
    assert image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8
    path = tmp_path / "game.gif"
    render.save_gif([image, env.render_rgb(0)], str(path))
    assert path.stat().st_size > 1000


def test_a_fogged_picture_shows_exactly_the_tiles_the_player_sees():
    """render.py draws fog wherever the view mask is False, one tile for one mask cell, and
    refuses a mask of another shape than the board."""
    env = GeneralsEnv(1, seed=4)
    env.reset()
    visible = env.visible(0, 1)
    rows = env.render(0, player=1).split("\n")[1:]
    fogged = np.array([[row[6 * c:6 * c + 6].strip() in ("?", "%") for c in range(12)] for row in rows])
    np.testing.assert_array_equal(fogged, ~visible)
    assert env.render(0, player=1) == render.render_text(env._board(0), visible)
    with pytest.raises(ValueError, match=r"a view must be a \(12, 12\) bool mask.*got shape \(12, 11\)"):
        render.render_text(env._board(0), visible[:, :11])


# ---------------------------------------------------------------------------------------------
# Real replays: every recorded move must be legal, and each game must end as it did
# ---------------------------------------------------------------------------------------------

REPLAYS = Path(__file__).resolve().parent / "data" / "replays"
# file: (final tick, winner, kills (killer, victim, tick)); from the replays' own README
REPLAY_OUTCOMES = {
    "B__3vr9Lx": (504, 0, [(0, 1, 503)]),
    "B__0ODRIg": (479, 0, []),
    "B__4UpvIl": (245, 1, []),
    "B__7rDTUx": (196, 1, []),
    "5XKpkibKU": (90, 1, [(1, 0, 89)]),
    "XTEqEX_AH": (376, 0, [(0, 1, 375)]),
    "HYnv4GQXp": (336, 0, [(0, 1, 335)]),
    "WG3LQWWVr": (1103, 0, [(0, 1, 1102)]),
    "qbyo38XUT": (249, 1, [(1, 0, 248)]),
    "c0GPKpEad": (741, 1, [(1, 0, 740)]),
    "s_0a5BA4F": (63, 1, []),
    "YDse0sxCr": (450, 1, []),
    "3USEbM7yQ": (689, 1, []),
    "TuDkBnRM0": (237, 1, [(1, 0, 236)]),  # P0's AFK entry comes first, then P1's capturing move
    "VQc3bt1mC": (72, -1, []),
    "example": (703, 6, [(6, 1, 75), (2, 0, 90), (5, 3, 135), (6, 5, 366), (4, 7, 384),
                         (4, 2, 548)]),
}


@pytest.mark.parametrize("name", sorted(REPLAY_OUTCOMES))
def test_real_replays_play_back_exactly(name):
    replay = replays.load_replay(REPLAYS / f"{name}.gioreplay")
    result = replays.play_replay(replay)
    final_tick, winner, kills = REPLAY_OUTCOMES[name]
    assert result["not_executed"] == [] and result["executed"] == len(replay.moves)
    assert (result["final_tick"], result["winner"], result["kills"]) == (final_tick, winner, kills)
    assert result["quits"] == sorted(replay.afks, key=lambda a: a[1])
    if kills and len(result["land"]) == 2:
        assert min(result["land"]) == 0 == min(result["army"])   # a capture transfers all the loser's land
    if name == "example":
        assert result["land"][4] == 124 and result["land"][6] == 232


def test_gior_files_load_directly_and_play_back():
    replay = replays.load_replay(REPLAYS / "input.gior")  # the server's lz-string compressed array
    assert (replay.version, replay.id, replay.width, replay.height, len(replay.usernames)) == (5, "Hc3zUXn8g", 24, 24, 8)
    result = replays.play_replay(replay)
    assert result["not_executed"] == [] and result["executed"] == len(replay.moves) == 1676
    assert (result["final_tick"], result["winner"]) == (646, 4)
    assert result["kills"] == [(3, 0, 75), (7, 1, 103), (4, 6, 113), (2, 5, 290), (4, 2, 367), (3, 7, 474), (4, 3, 645)]
    assert result["land"] == [0, 0, 0, 0, 371, 0, 0, 0]


# compressToUint8Array(text) of the JavaScript lz-string 1.5.0
LZ_STRING_VECTORS = {
    "": [64, 0], "A": [32, 144], "ABABABABAB": [32, 130, 21, 236, 72, 0],
    '[5,"x",{"a":[1,2,3]}]': [54, 133, 96, 52, 4, 64, 30, 22, 13, 225, 2, 24, 64, 92, 192, 35, 24, 4, 198, 3, 48, 23,
                              64, 95, 124, 128],
    "h\u00e9llo w\u00f6rld \u2713 \U0001d11e": [5, 132, 184, 54, 96, 246, 0, 64, 238, 6, 240, 39, 48, 4, 218, 134, 71,
                                              38, 160, 88, 55, 7, 139, 180, 0, 0],
}


@pytest.mark.parametrize("text", sorted(LZ_STRING_VECTORS))
def test_lz_decompress_matches_the_javascript_library(text):
    data = LZ_STRING_VECTORS[text]
    units = [data[i] << 8 | data[i + 1] for i in range(0, len(data), 2)]
    decoded = replays.lz_decompress(units)
    # JavaScript strings are UTF-16: a character outside the BMP is a surrogate pair
    assert decoded.encode("utf-16-le", "surrogatepass").decode("utf-16-le") == text


def test_bad_gior_files_give_one_line_errors(tmp_path):
    data = (REPLAYS / "input.gior").read_bytes()
    for name, content in (("truncated.gior", data[:len(data) // 2]), ("odd.gior", data[:101]),
                          ("noise.gior", bytes(range(256)) * 4)):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ValueError, match=name) as error:
            replays.load_replay(tmp_path / name)
        assert "\n" not in str(error.value)


def test_replay_command_prints_the_result(capsys, tmp_path):
    assert replays.main([str(REPLAYS / "5XKpkibKU.gioreplay")]) == 0
    out = capsys.readouterr().out
    result = replays.play_replay(replays.load_replay(REPLAYS / "5XKpkibKU.gioreplay"))
    assert f"final tick {result['final_tick']}, winner: minukesis (player 1)" in out
    assert "tick 89: minukesis (player 1) captured the general of SarcasticSapcioPL3 (player 0)" in out
    assert f"minukesis (player 1): land {result['land'][1]}, army {result['army'][1]}" in out
    (tmp_path / "bad.gioreplay").write_text("hello")
    assert replays.main([str(tmp_path / "bad.gioreplay")]) == 1
    assert capsys.readouterr().err.count("\n") == 1
    negative = json.loads((REPLAYS / "5XKpkibKU.gioreplay").read_text())
    negative["mapWidth"] = -5
    (tmp_path / "negative.gioreplay").write_text(json.dumps(negative))
    assert replays.main([str(tmp_path / "negative.gioreplay")]) == 1
    assert "negative.gioreplay: not a readable .gioreplay (JSON) replay (mapWidth must be a positive" in \
        capsys.readouterr().err


def test_replay_command_into_a_pipe_that_closes_early_ends_quietly():
    import subprocess
    import sys
    done = subprocess.run(f"{sys.executable} replays.py {REPLAYS / '5XKpkibKU.gioreplay'} | true",
                          shell=True, capture_output=True, text=True, cwd=Path(ge.__file__).parent)
    assert done.returncode == 0 and done.stderr in ("", ge.COMPILE_NOTICE + "\n")  # a cold numba cache says so


def test_replays_with_modifiers_or_new_tiles_are_refused_by_name():
    replay = replays.load_replay(REPLAYS / "5XKpkibKU.gioreplay")
    replay.modifiers = [1, 7]
    with pytest.raises(ValueError, match="CityState, Torus"):
        replays.play_replay(replay)
    replay.modifiers, replay.features = [], {"swamps": [5]}
    with pytest.raises(ValueError, match="swamps"):
        replays.play_replay(replay)


# Real games under the current server's rules. Their source states no licence, so they are not
# copied into this repository; the test runs where the developer set beside it is present.
V15_REPLAYS = Path(__file__).resolve().parent / "data" / "replays" / "v15plus"
V15_OUTCOMES = {  # from that folder's README: executed moves, final tick, winner, kills, land, army
    "MyNuwrc4g": (1054, 337, 2, [(2, 3, 162), (0, 1, 222), (4, 0, 248), (5, 4, 249), (2, 5, 336)],
                  [0, 0, 312, 0, 0, 0], [0, 0, 793, 0, 0, 0]),
    "wccUXL95D": (5414, 2076, 7, [(2, 0, 136), (2, 4, 177), (3, 5, 191), (3, 1, 200), (3, 6, 1350), (7, 3, 1886),
                                  (7, 2, 2075)], [0] * 7 + [638], [0] * 7 + [11666]),
    "s8BsB7Tfg": (1215, 364, 2, [(4, 5, 120), (4, 0, 145), (2, 6, 153), (4, 3, 200), (4, 1, 338), (2, 4, 363)],
                  [0, 0, 225, 0, 0, 0, 0], [0, 0, 708, 0, 0, 0, 0]),
}


@pytest.mark.parametrize("name", sorted(V15_OUTCOMES))
def test_version_15_and_16_replays_play_back_under_the_move_resolver(name):
    replay = replays.load_replay(V15_REPLAYS / f"{name}.gior")
    result = replays.play_replay(replay)
    assert replay.version >= 15
    assert (result["executed"], result["final_tick"], result["winner"], result["kills"], result["land"],
            result["army"]) == V15_OUTCOMES[name]
    assert len(replay.moves) - result["executed"] == len(result["not_executed"])
    assert result["general_trades"] == replay.general_trades


def test_the_official_version_16_regression_replay_with_a_general_trade():
    """s8BsB7Tfg: players 2 and 6 trade generals at tick 137 and both play on (2 kills 6 at 153);
    player 3 quits at 197; the official test's tile counts at tick 50 (the counter the moves
    are stamped with, after its 50th update)."""
    replay = replays.load_replay(V15_REPLAYS / "s8BsB7Tfg.gior")
    land_at = {}
    result = replays.play_replay(replay, on_tick=lambda tick, env: land_at.setdefault(
        tick, [int((env.owner[0] == p).sum()) for p in range(7)]))
    assert replay.general_trades == result["general_trades"] == [(2, 6, 137)]
    assert result["quits"] == [(3, 197)] and result["not_executed"] == []
    assert land_at[50] == [13, 20, 24, 15, 18, 19, 10] and len(land_at) == result["final_tick"] + 1


def test_classic_replays_under_the_move_resolver_lose_moves():
    """The replays' README: with the v15 resolver instead of the parity order, XTEqEX_AH loses 17
    recorded moves and ends otherwise."""
    replay = replays.load_replay(REPLAYS / "XTEqEX_AH.gioreplay")
    replay.version = 15
    result = replays.play_replay(replay)
    assert len(result["not_executed"]) == 17 and result["winner"] != 0


def test_replay_reports_every_move_it_did_not_execute_and_why():
    """A 4x2 board whose second row is mountains, P0's general on tile 0, P1's on tile 3; P0
    moves first on even ticks."""
    moves = [(1, 3, 2, 0, 2), (0, 0, 1, 0, 2),   # both step out
             (1, 3, 2, 0, 8),                    # P1 brings 3 to tile 2 (4 there)
             (0, 0, 1, 0, 16),                   # P0 gathers 8 on tile 1
             (0, 1, 2, 0, 18), (1, 2, 1, 0, 18),  # P0 takes tile 2 first, so P1's legal move from it fails
             (1, 0, 1, 0, 19),                   # not P1's tile
             (1, 3, 2, 0, 20),                   # P1 left in this tick, before its move
             (0, 0, 1, 0, 30)]                   # after the game's end
    replay = replays.Replay(13, "synthetic", 4, 2, ["a", "b"], [], [], [0, 3], [4, 5, 6, 7], moves, [(1, 20)])
    result = replays.play_replay(replay)
    assert (result["final_tick"], result["winner"], result["kills"], result["quits"]) == (21, 0, [], [(1, 20)])
    assert result["executed"] == 5
    assert result["not_executed"] == [(1, 2, 1, 18, "source lost"), (1, 0, 1, 19, "invalid"),
                                      (1, 3, 2, 20, "player gone"), (0, 0, 1, 30, "after the end")]
    assert result["land"] == [3, 1] and result["army"][1] == 1 + 6  # P1's general grew every other tick


def test_replay_errors_name_the_problem(tmp_path):
    bad = tmp_path / "bad.gioreplay"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.gioreplay: not JSON .* so not a .gioreplay replay") as error:
        replays.load_replay(bad)
    assert error.value.__cause__ is None and error.value.__suppress_context__  # one message, no chained traceback
    fields = json.loads((REPLAYS / "5XKpkibKU.gioreplay").read_text())
    del fields["afks"]
    (tmp_path / "no_afks.gioreplay").write_text(json.dumps(fields))
    with pytest.raises(ValueError, match="no_afks.gioreplay: the .gioreplay JSON has no field 'afks'"):
        replays.load_replay(tmp_path / "no_afks.gioreplay")
    (tmp_path / "binary.gioreplay").write_bytes((REPLAYS / "input.gior").read_bytes())
    with pytest.raises(ValueError, match="not text, so not a .gioreplay"):
        replays.load_replay(tmp_path / "binary.gioreplay")
    with pytest.raises(ValueError, match="missing.gior: cannot be read"):
        replays.load_replay(tmp_path / "missing.gior")
    replay = replays.load_replay(REPLAYS / "5XKpkibKU.gioreplay")
    replay.version = 18
    with pytest.raises(ValueError, match="5XKpkibKU.gioreplay: version 18"):
        replays.play_replay(replay)


def test_pop_valid_move_skips_what_the_server_would_skip():
    """Rules 4.4 on a 3x4 board: moves are popped until one is valid; the rest stay queued."""
    from collections import deque
    H, W = 3, 4
    owner = np.full(H * W, -1)
    army = np.zeros(H * W, dtype=np.int64)
    kind = np.zeros(H * W, dtype=np.int64)
    owner[[0, 3, 4, 5]] = 0
    army[[0, 3, 4, 5]] = [5, 5, 1, 5]
    kind[1] = ge.MOUNTAIN
    queue = deque([(6, 7), (4, 8), (0, 1), (3, 4), (0, 5), (None, 1), (5, 9, True, 7), (0, 4)])
    # not its tile; army 1; into a mountain; across the row's end; diagonal; not a tile; then valid
    action, move = ge.pop_valid_move(queue, 0, owner, kind, army, H, W)
    assert move == (5, 9, True, 7) and action == ge.encode_action(1, 1, ge.DOWN, True, W)
    assert list(queue) == [(0, 4)]
    assert ge.pop_valid_move(queue, 1, owner, kind, army, H, W) == (None, (0, 4)) and not queue
    assert ge.pop_valid_move(deque(), 0, owner, kind, army, H, W) == (None, None)
    assert ge.tile_move_action(np.int64(0), np.int64(4), False, H, W) == ge.encode_action(0, 0, ge.DOWN, False, W)


# ---------------------------------------------------------------------------------------------
# Replays out: the engine's games as server replays, read back
# ---------------------------------------------------------------------------------------------

def small_starts(n_envs, side, n_players, rng):
    """Start positions as a replay can state them (tick 0, each player only its general with 1),
    on small boards where the generals stand close: mountains, and neutral cities of 5-15."""
    N = side * side
    kind = np.where(rng.random((n_envs, N)) < 0.1, MOUNTAIN, np.where(rng.random((n_envs, N)) < 0.08, CITY, PLAIN))
    army = np.where(kind == CITY, rng.integers(5, 16, size=(n_envs, N)), 0).astype(np.int32)
    owner = np.full((n_envs, N), NEUTRAL, np.int8)
    for e in range(n_envs):
        tiles = rng.choice(N, n_players, replace=False)
        kind[e, tiles], owner[e, tiles], army[e, tiles] = GENERAL, np.arange(n_players), 1
    shape = (n_envs, side, side)
    return kind.astype(np.int8).reshape(shape), owner.reshape(shape), army.reshape(shape), np.zeros(n_envs, int)


@pytest.mark.parametrize("rules", ge.RULES)
@pytest.mark.parametrize("n_players, side", [(2, 4), (3, 5), (8, 7), (16, 9)])
def test_recorded_games_replay_to_the_engine_s_own_result(tmp_path, rules, n_players, side):
    """Seeded games of random movers that often attack generals, saved as .gioreplay files:
    play_replay reads each back and reproduces the engine's final tick, winner, kills (in order,
    with their captors), general trades, land and army per player; every recorded move is executed."""
    n_envs, max_ticks = 12, 250
    env = GeneralsEnv(n_envs, height=side, width=side, n_players=n_players, max_ticks=max_ticks,
                      seed=n_players * 31 + side, autoreset=False, rules=rules)
    rng, recorder = np.random.default_rng(side), replays.ReplayRecorder()
    kills, trades = [[] for _ in range(n_envs)], [[] for _ in range(n_envs)]
    obs, info = env.set_state(*small_starts(n_envs, side, n_players, rng))
    while info["active"].any():
        active, ticks = info["active"], env.tick.copy()
        actions = random_actions(env, info["action_mask"], rng, onto_generals=0.5)
        recorder.before(env)
        obs, reward, terminated, truncated, info = env.step(actions)
        recorder.after(env, actions, info, active)
        for e in np.flatnonzero(active):
            for what, a, b in info["events"][e].tolist():
                if what >= 0:
                    (kills if what == ge.CAPTURE else trades)[e].append((a, b, int(ticks[e])))
    ended_by_capture = 0
    for e in range(n_envs):
        path = tmp_path / f"game{e}.gioreplay"
        path.write_text(json.dumps(recorder.replay(e, [f"bot{p}" for p in range(n_players)], f"game{e}")))
        replay = replays.load_replay(path)
        assert replay.version == replays.REPLAY_VERSION[rules] and replay.usernames[1] == "bot1"
        result = replays.play_replay(replay, max_ticks=max_ticks)
        alive = np.flatnonzero(env.generals[e] >= 0)
        assert result["final_tick"] == env.tick[e]
        assert result["winner"] == (alive[0] if len(alive) == 1 else -1)
        assert result["kills"] == kills[e] and result["general_trades"] == trades[e]
        assert result["land"] == [int((env._owner[e] == p).sum()) for p in range(n_players)]
        assert result["army"] == [int(env._army[e][env._owner[e] == p].sum()) for p in range(n_players)]
        assert result["not_executed"] == [] and result["executed"] == len(replay.moves)
        ended_by_capture += len(alive) == 1
    assert sum(map(len, kills)) > 0 and (n_players > 3 or ended_by_capture > 0)


def test_a_recorded_general_trade_replays():
    """Two adjacent generals under the move resolver: at tick 4 each holds 3 and attacks the
    other's, so they trade (2 > 1 both ways); the replay file records the trade, and play_replay
    finds it again and plays on to the same board."""
    rows = ["A1G B1G", "# #"]
    env = scenario(rows, rules="v15")
    recorder = replays.ReplayRecorder()
    for tick in range(8):
        actions = [PASS, PASS] if tick != 4 else [move(env, 0, 0, RIGHT), move(env, 0, 1, LEFT)]
        active = env._active.copy()
        recorder.before(env)
        actions = np.array([[env.pass_action if a is None else a for a in actions]])
        _, _, _, _, info = env.step(actions)
        recorder.after(env, actions, info, active)
        assert (events(info) == [[ge.TRADE, 0, 1]]) == (tick == 4)
    data = recorder.replay(0, ["a", "b"], "trade")
    assert data["version"] == 16 and data["generalTrades"] == [[0, 1, 4]]
    moves = [(m["index"], m["start"], m["end"], m["is50"], m["turn"]) for m in data["moves"]]
    result = replays.play_replay(replays.Replay(16, "trade", 2, 2, ["a", "b"], [], [], data["generals"],
                                                data["mountains"], moves, []), max_ticks=8)
    assert result["general_trades"] == [(0, 1, 4)] and result["kills"] == [] and result["final_tick"] == 8
    assert result["land"] == [1, 1] and result["army"] == env.army[0, 0, ::-1].tolist()


def test_compiling_a_kernel_of_the_engine_is_said_once(monkeypatch, capsys):
    """A kernel of this repository numba compiles afresh (no cache) is announced on stderr, once per
    process; numba's compiling of a function from elsewhere is not."""
    import numba
    monkeypatch.setattr(ge.COMPILING, "said", False)
    numba.njit(lambda x: x + 1)(1)          # a function of the tests, not of the engine
    assert capsys.readouterr().err == ""
    numba.njit(ge._seed_numba.py_func)(3)   # the engine's function, in a dispatcher with no cache
    numba.njit(ge._seed_numba.py_func)(4)
    assert capsys.readouterr().err == ge.COMPILE_NOTICE + "\n"


@pytest.mark.slow
def test_a_cold_numba_cache_is_announced_and_a_warm_one_is_not(tmp_path):
    """In fresh interpreters on an empty NUMBA_CACHE_DIR: the first compiles the kernels a reset needs
    and says so, once; the second loads them from the cache and says nothing."""
    import os
    import subprocess
    import sys
    script = "import generals_env\ngenerals_env.GeneralsEnv(2, seed=0, max_ticks=5).reset()\n"
    runs = [subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                           cwd=Path(ge.__file__).parent, env={**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)})
            for _ in range(2)]
    assert [r.returncode for r in runs] == [0, 0], runs[0].stderr + runs[1].stderr
    assert [r.stderr for r in runs] == [ge.COMPILE_NOTICE + "\n", ""]


def test_gymnasium_takes_an_agent_spec_as_opponent_and_follows_its_render_conventions():
    import gymnasium
    env = gymnasium.make("gym_env:Generals-v0", opponent="flobot")
    obs, info = env.reset(seed=3)
    assert env.unwrapped.env.max_ticks == 400 and env.render() is None   # no render mode: nothing drawn
    ended, ticks = False, 0
    while not ended:
        obs, reward, terminated, truncated, info = env.step(env.unwrapped.env.pass_action)
        ended, ticks = terminated or truncated, ticks + 1
    assert terminated and info["winner"] == 1 and reward == -1.0   # FloBot finds a general that never moves
    assert ticks < 400
    with pytest.raises(ValueError, match="render_mode must be one of"):
        gym_env.GeneralsGymEnv(render_mode="human")
    with pytest.raises(ValueError, match="unknown agent"):
        gym_env.GeneralsGymEnv(opponent="nobody")


def test_gymnasium_maps_come_from_np_random_as_its_convention_says():
    """reset(seed) seeds np_random and the maps with it (the same seed, the same game); unseeded
    envs draw from fresh entropy (two differ); a reset without a seed goes on to the next map; a
    preset's board size, drawn once, stays that of the observation space."""
    first = [gym_env.GeneralsGymEnv().reset(seed=9)[0] for _ in range(2)]
    np.testing.assert_array_equal(*first)
    assert not np.array_equal(gym_env.GeneralsGymEnv().reset()[0], gym_env.GeneralsGymEnv().reset()[0])
    env = gym_env.GeneralsGymEnv()
    again = [env.reset(seed=9)[0], env.reset()[0], env.reset(seed=9)[0]]
    np.testing.assert_array_equal(again[0], first[0])
    np.testing.assert_array_equal(again[2], first[0])
    assert not np.array_equal(again[1], first[0])
    real = gym_env.GeneralsGymEnv(preset="1v1")
    assert all(real.reset(seed=s)[0].shape == real.observation_space.shape for s in range(6))


def test_pettingzoo_state_lies_in_its_state_space():
    env = pettingzoo_env.GeneralsParallelEnv(height=7, width=9)
    env.reset(seed=2)
    assert env.state_space.contains(env.state()) and env.state().shape == (3, 7, 9)
