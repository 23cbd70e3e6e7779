"""Rod types of shared colours from the detector's apparent widths, end to end: rendered stereo frames of the
`mixture-shared` preset (every colour held by thin and thick rods) → colour detection → stereo matching, whose
type is the one whose f d / z is nearest the widths of the two views (reconstruct.match)."""

import numpy as np
import pytest

from detect.color import ColorDetector
from detect.stage import aspect_ratios
from reconstruct.match import match_frame
from simulate.render import random_states, render_view
from simulate.rig import default_rig
from tracker.config import mixture_shared_colors
from tracker.evaluate import match_rods


def _truth_ids(det, truth):
    """Particle id of each detection matched to a visible truth rod of its colour (gate 5 px), else -1."""
    pid = np.full(len(det), -1)
    for c in np.unique(det["color"]):
        ts = np.nonzero((truth["color"] == c) & (truth["visible"] >= 0.5))[0]
        ds = np.nonzero(det["color"] == c)[0]
        ia, ib, _ = match_rods(np.c_[truth["x1"][ts], truth["y1"][ts]], np.c_[truth["x2"][ts], truth["y2"][ts]],
                               np.c_[det["x1"][ds], det["y1"][ds]], np.c_[det["x2"][ds], det["y2"][ds]], gate=5.0)
        pid[ds[ib]] = np.asarray(truth["particle"])[ts[ia]]
    return pid


@pytest.mark.parametrize("width_profiles, least", [(True, 0.99), (False, 0.95)])
def test_shared_colour_types_from_rendered_widths(width_profiles, least):
    exp = mixture_shared_colors()
    rig = default_rig(exp)
    det = ColorDetector(exp.palette, aspect=aspect_ratios(exp), width_profiles=width_profiles)
    right = total = 0
    for seed in (100, 101, 102):
        states = random_states(exp, seed=seed)
        dets, ids = [], []
        for cam in ("cam1", "cam2"):
            image, truth = render_view(exp, states, rig[cam], seed=seed, frame=0)
            dets.append(det(image))
            ids.append(_truth_ids(dets[-1], truth))
        fm = match_frame(dets[0], dets[1], rig, exp)
        rows = np.nonzero(fm.matched)[0]
        a, b = ids[0][fm.det[rows, 0]], ids[1][fm.det[rows, 1]]
        good = (a >= 0) & (a == b)  # both views on the same truth rod
        truth_type = np.asarray(states["rodtype"])[np.searchsorted(np.asarray(states["particle"]), a[good])]
        right += int(np.sum(fm.rodtype[rows[good]] == truth_type))
        total += int(good.sum())
    assert total >= 120  # three frames of 96 tracked rods, most seen in both views
    # measured over seeds 100-107: 354 of 354 typed right with the profile widths, 348 (98.3 %) with the band
    # widths; on these three seeds 1.0 and 0.98 (docs/detection.md, "Apparent width")
    assert right / total >= least
