"""What one image allows: the recall an ideal single-view detector could reach on the rendered benchmark frames.

Issue 5 asks the colour detector (and issue 11 the keypoint detector) for a recall of 99 % (97 %) of the
tracked rods at least half visible on rendered frames of the mixture preset, matched within 5 px of
symmetric endpoint distance (tracker.evaluate). In those frames about half of the rods have an end at
another rod, under which the tip may lie; how far under, one image does not say: the rod's tilt out of the
image plane sets its projected length, and the tilt is not seen. This script measures how far an *oracle*
gets, a detector that knows far more than any detector can:

- which rod every pixel shows (an owner map: the capsules of the renderer's geometry at the middle of the
  exposure, their pixel centres, the nearest surface; `owner_map`), so every visible pixel, its rod and the
  visible stretch of each rod along its true axis exactly;
- each rod's longest projected length over its directions, its "sin θ = 1" (`longest_projection`, through
  the camera's full model), exactly or with a multiplicative log-normal error (a detector has it from the
  apparent width and the aspect ratio: 5 % of a 7 px width is 0.35 px);
- that the rods' directions are isotropic (as the benchmark's `random_states`), so that the projected length
  ℓ = ℓ_max sin θ has about the density ℓ / (ℓ_max √(ℓ_max² − ℓ²));
- oracle A also knows the depth order at every junction: past the visible end of a rod, only nearer rods can
  hide its tip (one image shows the order where a rod's silhouette is cut or round, with blur and contrast
  permitting: a real detector lies between B and A there); oracle B does not: any rod there may.

A rod's tip past its visible stretch lies somewhere under the rods that cover the axis beyond it, up to
the first pixel where the rod would show (the wall, or for A a farther rod; past the image's edge, anywhere);
both oracles weigh the extensions of the two ends by the length prior truncated to what is possible
(uniform over the splits of a length between the ends) and take the guess of the two extensions that is most
likely within the gate (|e₁| + |e₂| ≤ 10 px: the perpendicular position and the visible ends are exact); the
rod is found when that guess is within the gate of the truth. The shipped colour detector (`detect.color`,
hand palette and ``aspect``, as in benchmarks/detect.py) is scored on the same rods, by the same categories.

The oracle leaves out what else carries depth in the frames (the shadows on the wall, and defocus, which
grows with the distance from the focal plane) and the blur that merges neighbouring rods, which takes
information away. Its owner map's visible share of each rod is compared with the renderer's in the output
(the renderer also counts the silhouette outside the image).

Usage:  python benchmarks/detect_ceiling.py [--frames 8] [--errors 0,0.05,0.1] [--seam 2] [--keypoint-frames N]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

from detect.color import ColorDetector  # noqa: E402
from detect.stage import aspect_ratios  # noqa: E402
from simulate.render import RenderOptions, _background, _check_states, _rod_geometry, random_states, render_view  # noqa: E402
from simulate.rig import default_rig  # noqa: E402
from tracker.config import mixture  # noqa: E402
from tracker.evaluate import match_rods  # noqa: E402

GATE = 5.0  # px, tracker.evaluate's detection gate: |e1| + |e2| <= 2 * GATE
STEP = 0.5  # px, samples along a rod's axis
SAMPLES = 4000  # Monte Carlo draws of a rod's length per guess
OUTSIDE = 400.0  # px: how far a tip past the image's edge may lie (the length prior limits it)
DIRECTIONS = 400  # directions a rod's longest projected length is searched over


def owner_map(geo: dict, height: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rod each pixel centre shows, from the renderer's geometry (`simulate.render._rod_geometry` without
    motion samples: one capsule per rod, "seg" (N, 4) px, "rad" (N, 2) px, "depth" (N, 2) m, "bulge" (N,) m).

    Returns
    -------
    owner : (height, width) int64 ndarray
        The nearest rod whose silhouette covers the pixel centre, -1 for the wall.
    zbuf : (height, width) float64 ndarray
        That rod's surface depth there, m (inf on the wall).
    n_inside : (N,) int64 ndarray
        Each rod's pixel centres in the image inside its silhouette.
    """
    seg, rad, dep, bulge = geo["seg"], geo["rad"], geo["depth"], geo["bulge"]
    zbuf = np.full((height, width), np.inf)
    owner = np.full((height, width), -1, np.int64)
    n_inside = np.zeros(len(seg), np.int64)
    for i in range(len(seg)):
        a, b = seg[i, :2], seg[i, 2:]
        r = rad[i].max() + 1
        x0, x1 = int(max(min(a[0], b[0]) - r, 0)), int(min(max(a[0], b[0]) + r + 1, width))
        y0, y1 = int(max(min(a[1], b[1]) - r, 0)), int(min(max(a[1], b[1]) + r + 1, height))
        if x1 <= x0 or y1 <= y0:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1]
        d = b - a
        t = np.clip(((xx - a[0]) * d[0] + (yy - a[1]) * d[1]) / max(float(d @ d), 1e-9), 0.0, 1.0)
        dist = np.hypot(xx - (a[0] + t * d[0]), yy - (a[1] + t * d[1]))
        radius = rad[i, 0] + t * (rad[i, 1] - rad[i, 0])
        inside = dist < radius
        n_inside[i] = np.count_nonzero(inside)
        # the renderer's depth: the axis, less the bulge of the round surface towards the camera
        z = dep[i, 0] + t * (dep[i, 1] - dep[i, 0]) - bulge[i] * np.sqrt(np.clip(1 - (dist / radius) ** 2, 0, 1))
        zb, ob = zbuf[y0:y1, x0:x1], owner[y0:y1, x0:x1]
        m = inside & (z < zb)
        zb[m] = z[m]
        ob[m] = i
    return owner, zbuf, n_inside


def longest_projection(cam, center: np.ndarray, length: np.ndarray) -> np.ndarray:
    """The longest projected length (px) of each rod (centre (N, 3) m, length (N,) m) over its directions
    (DIRECTIONS of them, evenly spread over a half sphere), through the camera's full model: its sin θ = 1."""
    k = np.arange(DIRECTIONS) + 0.5
    z = k / DIRECTIONS  # a Fibonacci half sphere
    phi = np.pi * (1 + 5 ** 0.5) * k
    e = np.c_[np.sqrt(1 - z ** 2) * np.cos(phi), np.sqrt(1 - z ** 2) * np.sin(phi), z]
    half = (length / 2)[:, None, None] * e[None]
    ends = np.concatenate([(center[:, None] - half).reshape(-1, 3), (center[:, None] + half).reshape(-1, 3)])
    px = cam.project(ends).reshape(2, len(center), DIRECTIONS, 2)
    return np.nanmax(np.linalg.norm(px[1] - px[0], axis=2), axis=1)


def _reach(owner: np.ndarray, zbuf: np.ndarray, i: int, start: np.ndarray, direction: np.ndarray, zref: float,
           depth_known: bool, seam: float) -> float:
    """How far (px) past `start` ((2,) px, along the unit `direction`) rod i's tip may lie, on the `owner_map`
    (`zref`: the rod's depth at that end, m): past its own pixels (its cap) and a
    seam of at most `seam` px of wall (which the blur of the frames closes), the stretch of other rods (with
    the depth order: only those nearer than `zref`) up to where rod i would show; 0 when no other rod
    follows (a free end). Leaving the image counts as hidden."""
    h, w = owner.shape
    q, own, other, wall = STEP, 0.0, 0.0, 0.0
    while q < 400:
        x, y = (int(round(v)) for v in start + direction * q)
        if not (0 <= x < w and 0 <= y < h):
            other = OUTSIDE  # the rod may go on anywhere out of the image
            break
        o = owner[y, x]
        if o == i and other == 0 and wall == 0:
            own = q
        elif o >= 0 and o != i and (not depth_known or zbuf[y, x] < zref):
            other = q - own
        elif o < 0 and other == 0 and q - own <= seam:
            wall = q - own
        else:
            break
        q += STEP
    return own + other if other > 0 else 0.0


def oracle_found(lo: float, reach1: float, reach2: float, lmax: float, hidden: tuple[float, float],
                 rng: np.random.Generator) -> bool:
    """Whether the oracle's best guess of the two ends' extensions lies within the gate of the truth.

    lo: the visible length (px); reach1, reach2: how far (px) past each visible end the tip may lie; lmax:
    the projected length at sin θ = 1 (px); hidden: the true extensions (px); rng: the Monte Carlo draws."""
    if reach1 + reach2 <= 0:
        return hidden[0] + hidden[1] <= 2 * GATE
    lm = max(lmax, lo + STEP)
    cdf = lambda x: 1.0 - np.sqrt(np.clip(1.0 - (min(x, lm) / lm) ** 2, 0.0, 1.0))  # noqa: E731
    a, b = cdf(lo), cdf(min(lo + reach1 + reach2, lm))
    if b - a < 1e-12:
        ell = np.full(SAMPLES, min(lo + reach1 + reach2, lm))
    else:
        ell = lm * np.sqrt(1.0 - (1.0 - rng.uniform(a, b, SAMPLES)) ** 2)
    x = ell - lo
    lo1, hi1 = np.maximum(0.0, x - reach2), np.minimum(reach1, x)
    x1 = lo1 + rng.uniform(0.0, 1.0, SAMPLES) * np.maximum(hi1 - lo1, 0.0)
    x2 = x - x1
    # the extensions are uniform over the split of each length: a length weighs as much as it has splits
    weight = np.maximum(hi1 - lo1, 0.0) if reach1 > 0 and reach2 > 0 else np.ones(SAMPLES)
    grid = np.arange(0.0, 400.0, 1.0)
    best, guess = -1.0, (0.0, 0.0)
    for g1 in grid[grid <= reach1 + 0.5]:
        d1 = np.abs(x1 - g1)
        near = d1 <= 2 * GATE
        if not near.any():
            continue
        for g2 in grid[grid <= reach2 + 0.5]:
            p = float(weight[near & (d1 + np.abs(x2 - g2) <= 2 * GATE)].sum())
            if p > best:
                best, guess = p, (g1, g2)
    return abs(hidden[0] - guess[0]) + abs(hidden[1] - guess[1]) <= 2 * GATE


def benchmark_scenes(n_frames: int):
    """The rendered frames of benchmarks/detect.py (seeds 100 + k, cam1, default looks)."""
    exp = mixture()
    cam = default_rig(exp)["cam1"]
    for k in range(n_frames):
        yield exp, random_states(exp, seed=100 + k), cam, RenderOptions(), 100 + k, k


def keypoint_scenes(n_frames: int):
    """The held-out frames of the keypoint tests (the "test" stream of seed 2024: 25-100 % of the rods,
    either camera, varied looks), as `detect.keypoint.data.render_frames` renders them."""
    from detect.keypoint.data import render_seed, training_scene

    for k in range(n_frames):
        seed = render_seed(2024, k, "test")
        yield (*training_scene(mixture(), seed), seed, 0)


def _found(truth, dt) -> set[int]:
    """The truth rows of one frame a detection matches, as `tracker.evaluate.detection_metrics` matches them
    (every truth rod of a colour takes part; the rods less than half visible then do not count)."""
    found = set()
    for c in np.unique(truth["color"]):
        a = np.flatnonzero(truth["color"] == c)
        b = np.flatnonzero(dt["color"] == c)
        ia, _, _ = match_rods(np.c_[truth["x1"][a], truth["y1"][a]], np.c_[truth["x2"][a], truth["y2"][a]],
                              np.c_[dt["x1"][b], dt["y1"][b]], np.c_[dt["x2"][b], dt["y2"][b]], gate=GATE)
        found |= set(a[ia][truth["visible"][a[ia]] >= 0.5].tolist())
    return found


def measure(name: str, scenes, detectors: dict, errors: list[float], seam: float) -> None:
    """Print the oracles' recall against the detectors' (`detectors`: name -> callable(experiment, image)
    giving a detection Table), overall and by how the rods' ends meet other rods."""
    rng = np.random.default_rng(0)
    rows = []  # per required rod: category, each detector found, oracle A / B found per error
    vis_diff = []
    n_frames = 0
    for exp, states, cam, options, seed, frame in scenes:
        n_frames += 1
        image, truth = render_view(exp, states, cam, seed=seed, frame=frame, options=options)
        found = [_found(truth, det(exp, image)) for det in detectors.values()]
        st = _check_states(exp, states)
        still = replace(options, motion_blur=False)
        geo = _rod_geometry(exp, st, cam, still, _background(cam, exp.box, still, seed).focus)
        owner, zbuf, n_inside = owner_map(geo, cam.height, cam.width)
        n = len(st["particle"])
        lmax_all = longest_projection(cam, st["center"], geo["length"])
        tips = geo["tips"]
        own_px = np.bincount(owner[owner >= 0], minlength=n)
        for i in range(n):
            if not exp.palette[int(st["color"][i])].tracked:
                continue
            p1, p2 = tips[i], tips[n + i]
            ell = float(np.linalg.norm(p2 - p1))
            if n_inside[i] > 0:
                vis_diff.append(own_px[i] / n_inside[i] - truth["visible"][i])
            if truth["visible"][i] < 0.5:
                continue
            if ell < 2 * STEP:  # end on: the oracle sees its blob
                c = np.round((p1 + p2) / 2).astype(int)
                seen = 0 <= c[0] < cam.width and 0 <= c[1] < cam.height and owner[c[1], c[0]] == i
                rows.append((0, *(i in f for f in found), *([seen] * 2 * len(errors))))
                continue
            u = (p2 - p1) / ell
            s = np.arange(0.0, ell + 1e-9, STEP)
            pts = p1 + s[:, None] * u
            xi, yi = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
            inside = (xi >= 0) & (xi < cam.width) & (yi >= 0) & (yi < cam.height)
            vis = np.zeros(len(s), bool)
            vis[inside] = owner[yi[inside], xi[inside]] == i
            if not vis.any():  # the renderer counts its silhouette visible, but not one axis pixel shows it
                rows.append((2, *(i in f for f in found), *([False] * 2 * len(errors))))
                continue
            sa, sb = float(s[vis][0]), float(s[vis][-1])
            hidden = (sa, ell - sb)
            z1, z2 = geo["depth"][i]
            reach_a = (_reach(owner, zbuf, i, p1 + sa * u, -u, z1, True, seam),
                       _reach(owner, zbuf, i, p1 + sb * u, u, z2, True, seam))
            reach_b = (_reach(owner, zbuf, i, p1 + sa * u, -u, z1, False, seam),
                       _reach(owner, zbuf, i, p1 + sb * u, u, z2, False, seam))
            category = 0 if sum(reach_b) == 0 else (1 if sum(reach_a) == 0 else 2)
            lmax0 = lmax_all[i]
            res = []
            for err in errors:
                lmax = lmax0 * float(np.exp(err * rng.standard_normal()))
                res += [oracle_found(sb - sa, *reach_a, lmax, hidden, rng),
                        oracle_found(sb - sa, *reach_b, lmax, hidden, rng)]
            rows.append((category, *(i in f for f in found), *res))
    if not rows:
        print(f"## {name}: {n_frames} frames, no required rods")
        return
    r = np.array(rows, float)
    cat, nd = r[:, 0], len(detectors)
    got = r[:, 1:1 + nd]
    orc = r[:, 1 + nd:]
    vd = np.array(vis_diff)
    print(f"## {name}: {n_frames} frames, {len(r)} required rods (tracked, visible >= 0.5)")
    print(f"the owner map's visible share of the tracked rods against the renderer's: median difference "
          f"{np.median(vd):+.3f}, |difference| 90th percentile {np.percentile(np.abs(vd), 90):.3f}")
    print()
    print("| error of the projected length at sin θ = 1 | oracle A: depth order known | oracle B: not known | "
          + " | ".join(detectors) + " |")
    print("| ---: | ---: | ---: |" + " ---: |" * nd)
    for j, err in enumerate(errors):
        print(f"| {100 * err:.0f} % | {orc[:, 2 * j].mean():.3f} | {orc[:, 2 * j + 1].mean():.3f} | "
              + " | ".join(f"{v:.3f}" for v in got.mean(axis=0)) + " |")
    print()
    print("| rods | share | " + " | ".join(detectors) +
          f" | oracle A | oracle B (both at {100 * errors[-1]:.0f} % length error) |")
    print("| --- | ---: |" + " ---: |" * nd + " ---: | ---: |")
    for label, m in (("both ends free (no other rod past either)", cat == 0),
                     ("an end at another rod, lying on it (depth order)", cat == 1),
                     ("an end at a nearer rod (the tip may be under it)", cat == 2)):
        print(f"| {label} | {m.mean():.3f} | " + " | ".join(f"{v:.3f}" for v in got[m].mean(axis=0))
              + f" | {orc[m, -2].mean():.3f} | {orc[m, -1].mean():.3f} |")
    print()


def _color(exp, image):
    return ColorDetector(exp.palette, aspect=aspect_ratios(exp))(image)


_MODEL: list = []


def _keypoint(exp, image):
    from detect.keypoint import detect_rods_keypoint, load_model

    if not _MODEL:
        _MODEL.append(load_model())
    return detect_rods_keypoint(image, palette=exp.palette, model=_MODEL[0], device="cpu")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=8, help="rendered frames (those of benchmarks/detect.py)")
    ap.add_argument("--errors", default="0,0.05,0.1",
                    help="relative errors (log-normal sigma) of the projected length at sin θ = 1, comma-separated")
    ap.add_argument("--seam", type=float, default=2.0,
                    help="px of wall between a rod's end and another rod that count as contact (the frames' blur)")
    ap.add_argument("--keypoint-frames", type=int, default=0,
                    help="also the keypoint tests' held-out frames (needs torch for the keypoint column)")
    args = ap.parse_args(argv)
    errors = [float(v) for v in args.errors.split(",")]
    measure("rendered frames of benchmarks/detect.py (mixture preset, cam1, seeds 100 + k)",
            benchmark_scenes(args.frames), {"colour detector": _color}, errors, args.seam)
    if args.keypoint_frames:
        dets = {"colour detector": _color}
        try:
            import torch  # noqa: F401

            dets["keypoint model (shipped)"] = _keypoint
        except ImportError:
            print("(torch is not installed: no keypoint column)")
        measure("held-out frames of the keypoint tests (seed 2024, test stream)", keypoint_scenes(args.keypoint_frames),
                dets, errors, args.seam)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
