"""Decoding the network's maps into rods: peaks, sub-pixel centres, order-free axes, endpoint snapping.

For each image of a batch:

1. **Peaks**: a cell is a candidate centre of class c where its centre probability is a local maximum of
   its 3 × 3 neighbourhood (non-maximum suppression by max pooling) and at least `threshold`.
2. **Sub-pixel centre, axis, width**: the regressions of the 3 × 3 cells around the peak, weighted by their
   probability squared: centre = cell centre + offset, the doubled-angle axis vector ℓ (cos 2θ, sin 2θ)
   averaged and turned back into the half-vector ℓ (cos θ, sin θ) (the sign does not matter: the two ends
   are c ± h), the width.
3. **Endpoint snapping**: each end c ± h moves to the visible end the endpoint maps of the same class point
   to, when one lies within `snap_radius`: among the cells of a 5 × 5 window whose endpoint probability is
   at least `end_threshold` and whose predicted end (cell centre + end offset) is within the radius, the most
   probable one and the probability-weighted mean of the predictions within 1.5 px of it. Covered ends keep
   the regressed position.
4. **Duplicates**: of two rods (any classes) whose symmetric endpoint distance is below `duplicate_px`
   only the more probable one stays (one rod read as two similar colours).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from detect.keypoint.model import AXIS_SCALE, STRIDE, WIDTH_SCALE, split_outputs

__all__ = ["decode_maps", "remove_duplicates"]


def _gather(maps: torch.Tensor, b: torch.Tensor, ys: torch.Tensor, xs: torch.Tensor) -> torch.Tensor:
    """Values of maps (N, K, h, w) at (b, :, ys, xs) with ys, xs (P, M) → (P, M, K); zero outside the map."""
    h, w = maps.shape[-2:]
    inside = (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
    yc = ys.clamp(0, h - 1)
    xc = xs.clamp(0, w - 1)
    vals = maps[b[:, None], :, yc, xc]  # (P, M, K)
    return vals * inside[..., None].to(vals.dtype)


def _to_px(cell: torch.Tensor) -> torch.Tensor:
    """Cell coordinates (cell j spans [j, j + 1)) to px (pixel centres at integers)."""
    return cell * STRIDE - 0.5


def decode_maps(out: torch.Tensor, n_classes: int, *, groups: list[int] | None = None, threshold: float = 0.3,
                end_threshold: float = 0.2, snap_radius: float = 12.0, classes: list[int] | None = None,
                max_rods: int = 2000, duplicate_px: float = 3.0) -> list[dict[str, np.ndarray]]:
    """Rods from raw network outputs.

    Parameters
    ----------
    out : (N, 2C + 7G, h, w) tensor
        `detect.keypoint.model.RodNet` outputs.
    n_classes : int
        C.
    groups : list of int, optional
        Regression group of every class (`RodNet.groups`); default all 0.
    threshold : float
        Least centre probability of a rod.
    end_threshold : float
        Least endpoint probability for snapping an end.
    snap_radius : float
        Largest move of an end by snapping, px (0: no snapping).
    classes : list of int, optional
        Classes to decode (default all).
    max_rods : int
        Most candidates per image (the most probable).
    duplicate_px : float
        Symmetric endpoint distance below which two rods are one (0: keep all).

    Returns
    -------
    list of dict, one per image
        cls (M,) int, p1 (M, 2), p2 (M, 2) px, width (M,) px, score (M,) — float64 ndarrays.
    """
    grp = torch.as_tensor([0] * n_classes if groups is None else list(groups), device=out.device)
    maps = split_outputs(out, n_classes, int(grp.max()) + 1)
    heat = torch.sigmoid(maps["centre"].float())
    if classes is not None:
        keep = torch.zeros(n_classes, dtype=torch.bool, device=heat.device)
        keep[list(classes)] = True
        heat = heat * keep.view(1, -1, 1, 1)
    peak = (heat == F.max_pool2d(heat, 3, stride=1, padding=1)) & (heat >= threshold)
    b, c, y, x = torch.nonzero(peak, as_tuple=True)
    score = heat[b, c, y, x]
    results = []
    n_img = out.shape[0]
    if len(b) == 0:
        empty = np.zeros(0)
        return [{"cls": np.zeros(0, np.int64), "p1": np.zeros((0, 2)), "p2": np.zeros((0, 2)), "width": empty,
                 "score": empty} for _ in range(n_img)]
    # 3 x 3 neighbourhood, weights = probability² of the peak's class
    d = torch.arange(-1, 2, device=out.device)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    ys = y[:, None] + dy.reshape(1, -1)
    xs = x[:, None] + dx.reshape(1, -1)
    hh = _gather(heat, b, ys, xs)  # (P, 9, C)
    wgt = hh[torch.arange(len(c)), :, c] ** 2  # (P, 9)
    n, g = maps["offset"].shape[:2]
    reg = torch.cat([maps["offset"], maps["axis"], maps["width"]], dim=2).float()  # (N, G, 5, h, w)
    rv = _gather(reg.reshape(n, g * 5, *reg.shape[-2:]), b, ys, xs).reshape(len(b), 9, g, 5)
    rv = rv[torch.arange(len(b)), :, grp[c]]  # (P, 9, 5): the regressions of the peak's group
    wsum = wgt.sum(1).clamp_min(1e-12)
    cx = ((xs + 0.5 + rv[..., 0]) * wgt).sum(1) / wsum
    cy = ((ys + 0.5 + rv[..., 1]) * wgt).sum(1) / wsum
    ax = (rv[..., 2] * wgt).sum(1) / wsum
    ay = (rv[..., 3] * wgt).sum(1) / wsum
    width = ((rv[..., 4] * wgt).sum(1) / wsum) * WIDTH_SCALE
    length = torch.hypot(ax, ay) * AXIS_SCALE
    theta = 0.5 * torch.atan2(ay, ax)
    half = torch.stack([length * torch.cos(theta), length * torch.sin(theta)], 1)
    centre = torch.stack([_to_px(cx), _to_px(cy)], 1)
    ends = torch.stack([centre - half, centre + half], 1)  # (P, 2, 2) px
    if snap_radius > 0:
        ends = _snap(ends, b, c, grp[c], torch.sigmoid(maps["endpoint"].float()), maps["end_offset"].float(),
                     end_threshold, snap_radius)
    b_np = b.cpu().numpy()
    cls_np = c.cpu().numpy().astype(np.int64)
    ends_np = ends.double().cpu().numpy()
    width_np = width.double().cpu().numpy()
    score_np = score.double().cpu().numpy()
    for i in range(n_img):
        rows = np.nonzero(b_np == i)[0]
        rows = rows[np.argsort(-score_np[rows], kind="stable")][:max_rods]
        res = {"cls": cls_np[rows], "p1": ends_np[rows, 0], "p2": ends_np[rows, 1],
               "width": np.maximum(width_np[rows], 0.0), "score": score_np[rows]}
        if duplicate_px > 0:
            keep = remove_duplicates(res["p1"], res["p2"], res["score"], duplicate_px)
            res = {k: v[keep] for k, v in res.items()}
        results.append(res)
    return results


def _snap(ends: torch.Tensor, b: torch.Tensor, c: torch.Tensor, g: torch.Tensor, eheat: torch.Tensor,
          eoff: torch.Tensor, end_threshold: float, radius: float) -> torch.Tensor:
    """Move each end to the visible end the endpoint maps predict nearby (module docstring, step 3)."""
    P = ends.shape[0]
    e = ends.reshape(2 * P, 2)
    bb = b.repeat_interleave(2)
    cc = c.repeat_interleave(2)
    gg = g.repeat_interleave(2)
    n, ng = eoff.shape[:2]
    cell = (e + 0.5) / STRIDE
    ix = torch.floor(cell[:, 0]).long()
    iy = torch.floor(cell[:, 1]).long()
    d = torch.arange(-2, 3, device=e.device)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    ys = iy[:, None] + dy.reshape(1, -1)
    xs = ix[:, None] + dx.reshape(1, -1)
    hv = _gather(eheat, bb, ys, xs)[torch.arange(2 * P), :, cc]  # (2P, 25)
    ov = _gather(eoff.reshape(n, ng * 2, *eoff.shape[-2:]), bb, ys, xs).reshape(2 * P, 25, ng, 2)
    ov = ov[torch.arange(2 * P), :, gg]  # (2P, 25, 2)
    px = _to_px(xs + 0.5 + ov[..., 0])
    py = _to_px(ys + 0.5 + ov[..., 1])
    pts = torch.stack([px, py], -1)  # (2P, 25, 2)
    dist = torch.linalg.norm(pts - e[:, None, :], dim=-1)
    ok = (hv >= end_threshold) & (dist <= radius)
    score = torch.where(ok, hv, torch.zeros_like(hv))
    best = score.argmax(1)
    has = ok.any(1)
    bp = pts[torch.arange(2 * P), best]  # (2P, 2)
    near = ok & (torch.linalg.norm(pts - bp[:, None, :], dim=-1) <= 1.5)
    w = torch.where(near, hv, torch.zeros_like(hv))
    mean = (pts * w[..., None]).sum(1) / w.sum(1, keepdim=True).clamp_min(1e-12)
    snapped = torch.where(has[:, None], mean, e)
    return snapped.reshape(P, 2, 2)


def remove_duplicates(p1: np.ndarray, p2: np.ndarray, score: np.ndarray, tol: float) -> np.ndarray:
    """Indices of the rods to keep: of two rods closer than `tol` (symmetric endpoint distance, px) the one
    with the higher score; in score order.
    """
    n = len(score)
    if n < 2:
        return np.arange(n)
    order = np.argsort(-score, kind="stable")
    a1, a2 = p1[order], p2[order]
    d_same = (np.linalg.norm(a1[:, None] - a1[None], axis=2) + np.linalg.norm(a2[:, None] - a2[None], axis=2)) / 2
    d_swap = (np.linalg.norm(a1[:, None] - a2[None], axis=2) + np.linalg.norm(a2[:, None] - a1[None], axis=2)) / 2
    close = np.minimum(d_same, d_swap) < tol
    alive = np.ones(n, dtype=bool)
    for i in range(n):
        if alive[i]:
            later = close[i, i + 1:]
            alive[i + 1:][later] = False
    return order[alive]
