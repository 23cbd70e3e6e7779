"""Data of the colour-detector tests: rendered frames of the mixture preset (in memory only), stacked tables."""

import numpy as np

from tracker.store import Table


def render_mixture(seeds, cam="cam1", experiment=None):
    """Rendered (image, truth) pairs of random states of the mixture preset, one per seed."""
    from simulate.render import random_states, render_view
    from simulate.rig import default_rig
    from tracker.config import mixture

    exp = experiment or mixture()
    rig = default_rig(exp)
    out = []
    for k, s in enumerate(seeds):
        states = random_states(exp, seed=int(s))
        out.append(render_view(exp, states, rig[cam], seed=int(s), frame=k))
    return out


def stack(tables):
    """Tables of single frames into one, with a frame column numbered in order (unless present)."""
    parts = []
    for k, t in enumerate(tables):
        cols = dict(t.columns)
        if "frame" not in cols:
            cols = {"frame": np.full(len(t), k, np.int32), **cols}
        parts.append(Table(cols))
    return Table.concat(parts)


#: BGR of the red rods of the drawn scenes, and of their wall.
RED = (65, 48, 118)
WALL = (152, 150, 145)


def free_red_rods(width, height, x0, dx):
    """A wall image (height, width) with ten free red rods, 7 px lines with round caps (80 px silhouettes: the
    frame's rod lengths for `_length_prior`), centred at x0 + dx k, y 90 or 150, at -60 + 13 k degrees."""
    import cv2

    img = np.full((height, width, 3), WALL, np.uint8)
    for k in range(10):
        a = np.radians(-60 + 13 * k)
        c = np.array([x0 + dx * k, 90.0 + 60 * (k % 2)])
        d = 36.5 * np.array([np.cos(a), np.sin(a)])
        cv2.line(img, tuple(np.rint(c - d).astype(int)), tuple(np.rint(c + d).astype(int)), RED, 7, cv2.LINE_AA)
    return img
