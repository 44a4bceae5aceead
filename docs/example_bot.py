"""A bot of one's own in the arena: each tick, its largest army moves, whole, onto a neighbour it
does not own (an enemy tile first, then neutral land); it waits while no such move is legal.

    python evaluate.py match py:docs/example_bot.py:Expander flobot --games 20
    python bot.py online py:docs/example_bot.py:Expander --server URL --game-id ROOM
"""
import numpy as np

import generals_env as ge


class Expander(ge.Agent):
    """One seat per game, from its observation alone (what a bot-API client sees)."""

    def act(self, env, obs, action_mask, active=None):
        games, views, masks, out = self._one_seat(obs, action_mask, active)
        plane = ge.OBS_PLANES.index
        for g, view, mask in zip(games, views, masks):
            H, W = view.shape[1:]
            moves = np.flatnonzero(mask[:-1])
            moves = moves[moves % 2 == 0]                  # whole armies, not halves
            if len(moves) == 0:
                continue
            tile, direction = moves // 8, moves // 2 % 4
            row, col = tile // W + ge.DIRECTION_ROW[direction], tile % W + ge.DIRECTION_COL[direction]
            army = view[plane("own_army")].reshape(-1)[tile]
            target = 2 * view[plane("enemy")][row, col] + view[plane("neutral")][row, col]  # 0: own land
            best = np.lexsort((army, target))[-1]          # the best target, then the largest army
            if target[best] > 0 and army[best] > 1:
                out[g, 0] = moves[best]
        return out
