"""Pictures of a generals.io board: text (one line a row), an RGB image in the look of generals.io
(matplotlib, drawn off screen) and animated GIFs of such images.

A board is a dict of kind, owner, army ((H, W) arrays, tile codes of maps.py) and tick; a view
is an optional (H, W) bool mask of the tiles a player sees (``GeneralsEnv.visible``), everything
else drawn as fog. Imports maps.py alone of the project.
"""
from __future__ import annotations

import os

import numpy as np

from maps import CITY, GENERAL, MAX_PLAYERS, MOUNTAIN

PLAYER_COLOURS = ["#e6311f", "#2770d4", "#008000", "#008080", "#f08c3b", "#800080",
                  "#7f3c0a", "#b03060", "#4b0082", "#9acd32", "#ff1493", "#00ced1",
                  "#daa520", "#708090", "#2e8b57", "#ff6347"]


def check_view(visible, shape) -> np.ndarray:
    """The view mask as an (H, W) bool array, or a ValueError naming its wrong shape."""
    visible = np.asarray(visible, dtype=bool)
    if visible.shape != shape:
        raise ValueError(f"a view must be a {shape} bool mask like the board, got shape {visible.shape}")
    return visible


TEXT_LEGEND = ("A, B, ...: a player's tile and its army (A is player 0); G: a general, C: a city; "
               "#: mountain; .: empty neutral land; ?: fog; %: a mountain or city in the fog")


def render_text(board: dict, visible: np.ndarray | None = None) -> str:
    """Text picture of one board dict (kind, owner, army (H, W), tick): 6 characters a tile, the
    owner's letter, the army (up to 999) and G or C, then a space (TEXT_LEGEND says what each means)."""
    kind, owner, army = board["kind"], board["owner"], board["army"]
    H, W = kind.shape
    visible = np.ones((H, W), dtype=bool) if visible is None else check_view(visible, (H, W))
    lines = [f"tick {board['tick']}"]
    for r in range(H):
        cells = []
        for c in range(W):
            k, o, a = kind[r, c], owner[r, c], army[r, c]
            if not visible[r, c]:
                cells.append("  %   " if k in (MOUNTAIN, CITY) else "  ?   ")
            elif k == MOUNTAIN:
                cells.append("  #   ")
            else:
                tag = {CITY: "C", GENERAL: "G"}.get(int(k), " ")
                who = "." if o < 0 else chr(ord("A") + int(o))
                cells.append(f"{who}{min(int(a), 999):>3d}{tag} " if (a or o >= 0 or k == CITY)
                             else "  .   ")
        lines.append("".join(cells))
    return "\n".join(lines)


def render_rgb(board: dict, visible: np.ndarray | None = None, tile_px: int = 36,
               caption: str | None = None) -> np.ndarray:
    """Draw one board with matplotlib: player colours, crowns for generals, city and mountain
    symbols, army numbers, dark fog, and the turn above the board followed by the lines of an
    optional ``caption`` (e.g. which colour is which agent). Returns an RGB uint8 array."""
    from matplotlib import colors
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    kind, owner, army = board["kind"], board["owner"], board["army"]
    H, W = kind.shape
    visible = np.ones((H, W), dtype=bool) if visible is None else check_view(visible, (H, W))
    image = np.empty((H, W, 3))
    image[:] = colors.to_rgb("#dcdcdc")                      # visible neutral land
    image[kind == MOUNTAIN] = colors.to_rgb("#bbbbbb")
    image[(kind == CITY) & (owner < 0)] = colors.to_rgb("#808080")
    for p in range(MAX_PLAYERS):
        image[owner == p] = colors.to_rgb(PLAYER_COLOURS[p])
    image[~visible] = colors.to_rgb("#393939")
    lines = [f"turn {board['tick'] // 2}  (tick {board['tick']})"] + ([] if caption is None else caption.splitlines())
    header = 1 + 0.5 * (len(lines) - 1)  # header height in tiles: one line each, in a smaller font past the first
    fig = Figure(figsize=(W * tile_px / 100, (H + header) * tile_px / 100), dpi=100)
    ax = fig.add_axes((0, 0, 1, H / (H + header)))
    ax.imshow(image, interpolation="nearest")
    ax.set_xticks(np.arange(-0.5, W), minor=True)
    ax.set_yticks(np.arange(-0.5, H), minor=True)
    ax.grid(which="minor", color="black", linewidth=0.5)
    ax.tick_params(which="both", length=0, labelbottom=False, labelleft=False)
    font = max(5, tile_px // 4)
    for r in range(H):
        for c in range(W):
            k, v = kind[r, c], visible[r, c]
            if k == MOUNTAIN or (not v and k == CITY):
                ax.text(c, r, "\u25b2", ha="center", va="center", fontsize=font * 1.6,
                        color="#555555" if v else "#666666")
            elif v and k == CITY:
                ax.text(c, r - 0.22, "\u2302", ha="center", va="center", fontsize=font, color="w")
            elif v and k == GENERAL:
                ax.text(c, r - 0.22, "\u265b", ha="center", va="center", fontsize=font, color="w")
            if v and k != MOUNTAIN and (army[r, c] or owner[r, c] >= 0):
                ax.text(c, r + 0.12, str(int(army[r, c])), ha="center", va="center",
                        fontsize=font, color="w", fontweight="bold")
    top = fig.add_axes((0, H / (H + header), 1, header / (H + header)))
    top.axis("off")
    top.text(0.01, 0.5, "\n".join(lines), va="center", fontsize=font * 1.2 if caption is None else font * 1.05,
             linespacing=1.3)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def save_gif(frames, path: str, fps: float = 8.0):
    """Write RGB frames (a list of (h, w, 3) uint8 arrays) as an animated GIF, atomically."""
    from PIL import Image
    if not frames:
        raise ValueError("save_gif: no frames")
    images = [Image.fromarray(f) for f in frames]
    folder, name = os.path.split(os.path.abspath(path))
    tmp = os.path.join(folder, f".{name}.{os.getpid()}.tmp")  # hidden, like nets.atomic_write's
    try:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=int(1000 / fps), loop=0)
        os.replace(tmp, path)
    finally:   # a failed write leaves nothing beside the target
        if os.path.exists(tmp):
            os.remove(tmp)
