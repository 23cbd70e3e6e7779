"""Metrics of a processed drop against synthetic ground truth (DESIGN.md "Metrics").

The same definitions serve tests, benchmarks and ``rodtrack evaluate``:

- detection, per camera: truth rods with visible ≥ 0.5 are matched to detections of the same colour by
  Hungarian assignment on the symmetric endpoint distance, gate 5 px → recall, precision, endpoint error
  median and 95th percentile (px). A detection matched to a truth rod that is mostly hidden (visible < 0.5)
  counts neither as a hit nor as a false positive;
- 3D: symmetric endpoint error of matched rods (per frame and colour, Hungarian, gate 5 mm), median and
  95th percentile;
- tracking: per truth rod and frame the track that covers it (gate 2 mm); IDF1 (Ristani et al. 2016),
  identity switches and MOTA (CLEAR MOT, Bernardin & Stiefelhagen 2008);
- velocity: RMSE of the fitted centre velocity against truth relative to the mean truth speed; the same for
  the angular velocity perpendicular to the rod axis (spin about the long axis is invisible to cameras);
- collisions: detected events matched to truth events of the same particle and kind within ±2 frames →
  precision, recall, F1 for particle and wall collisions, and the wall/particle confusion;
- physics: Haff time per component and energy kind fitted to the measured energies and to the truth
  energies of the same (tracked) rods, their relative error, and the same for E1/E2, E_T1/E_T2, E_R1/E_R2.

`evaluate_experiment` runs every metric whose tables exist and returns them under the names above
(``rodtrack evaluate``).

Symmetric endpoint distance of rods a and b: ``min(|a1-b1| + |a2-b2|, |a1-b2| + |a2-b1|) / 2``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from tracker.store import Table

__all__ = [
    "CollisionMetrics",
    "DetectionMetrics",
    "ReconstructionMetrics",
    "TrackingMetrics",
    "VelocityMetrics",
    "collision_metrics",
    "detection_metrics",
    "evaluate_experiment",
    "match_rods",
    "physics_metrics",
    "reconstruction_metrics",
    "rod_distance",
    "track_truth_matches",
    "tracking_metrics",
    "truth_endpoints",
    "truth_events",
    "velocity_metrics",
]

_BIG = 1e12


def rod_distance(a1: np.ndarray, a2: np.ndarray, b1: np.ndarray, b2: np.ndarray) -> np.ndarray:
    """Symmetric endpoint distance of rods, broadcasting over leading axes.

    Parameters
    ----------
    a1, a2, b1, b2 : (..., D) float ndarray
        Endpoints (D = 2 px or 3 m).

    Returns
    -------
    (...) float ndarray
        ``min(|a1-b1| + |a2-b2|, |a1-b2| + |a2-b1|) / 2``, in the unit of the input.
    """
    same = np.linalg.norm(a1 - b1, axis=-1) + np.linalg.norm(a2 - b2, axis=-1)
    swap = np.linalg.norm(a1 - b2, axis=-1) + np.linalg.norm(a2 - b1, axis=-1)
    return np.minimum(same, swap) / 2


def match_rods(a1: np.ndarray, a2: np.ndarray, b1: np.ndarray, b2: np.ndarray, *,
               gate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hungarian assignment of rods a to rods b on the symmetric endpoint distance, within a gate.

    Parameters
    ----------
    a1, a2 : (N, D) float ndarray
    b1, b2 : (M, D) float ndarray
    gate : float
        Largest distance of a match (same unit).

    Returns
    -------
    ia : (K,) int ndarray
        Matched rows of a.
    ib : (K,) int ndarray
        Matched rows of b.
    dist : (K,) float ndarray
        Their distances (≤ gate).
    """
    if len(a1) == 0 or len(b1) == 0:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    d = rod_distance(a1[:, None], a2[:, None], b1[None], b2[None])
    cost = np.where(np.isfinite(d) & (d <= gate), d, _BIG)
    ia, ib = linear_sum_assignment(cost)
    ok = cost[ia, ib] < _BIG
    return ia[ok], ib[ok], d[ia[ok], ib[ok]]


def _groups(*keys: np.ndarray) -> dict[tuple, np.ndarray]:
    """Row indices grouped by the tuple of key columns."""
    if len(keys[0]) == 0:
        return {}
    stacked = np.column_stack(keys)
    uniq, inv = np.unique(stacked, axis=0, return_inverse=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    splits = np.split(order, np.cumsum(np.bincount(inv, minlength=len(uniq)))[:-1])
    return {tuple(int(v) for v in u): s for u, s in zip(uniq, splits, strict=True)}


def _xy(t: Table, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (np.column_stack([t["x1"][rows], t["y1"][rows]]).astype(np.float64),
            np.column_stack([t["x2"][rows], t["y2"][rows]]).astype(np.float64))


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else float("nan")


def _percentiles(err: np.ndarray) -> tuple[float, float]:
    if len(err) == 0:
        return float("nan"), float("nan")
    return float(np.median(err)), float(np.percentile(err, 95))


# --------------------------------------------------------------------------------------------------------
# detection
# --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DetectionMetrics:
    """Detection metrics of one camera (px)."""

    recall: float
    precision: float
    err_median: float
    err_p95: float
    n_truth: int
    n_detections: int
    n_matched: int

    def as_dict(self) -> dict[str, float]:
        """Plain dict (for JSON)."""
        return asdict(self)


def detection_metrics(truth: Table, det: Table, *, tracked: np.ndarray | list[int] | None = None,
                      gate: float = 5.0, min_visible: float = 0.5) -> DetectionMetrics:
    """Compare detections with truth rods of one camera.

    Parameters
    ----------
    truth : Table
        frame, color, x1, y1, x2, y2 (px), visible (fraction) — ``/truth/detections/<cam>`` with its
        colour column (the renderer writes one; `truth_endpoints` adds it otherwise).
    det : Table
        frame, color, x1, y1, x2, y2 (px) — ``/detections/<cam>``.
    tracked : sequence of int, optional
        Palette indices that count; default: every colour in `truth`.
    gate : float
        Largest symmetric endpoint distance of a match, px.
    min_visible : float
        Truth rods less visible than this are not required (and detections of them are not false).

    Returns
    -------
    DetectionMetrics
        recall = hits / required truth rods; precision = hits / (detections − detections of hidden rods).
    """
    tracked_set = set(np.unique(truth["color"]).tolist()) if tracked is None else {int(c) for c in tracked}
    tsel = np.isin(truth["color"], list(tracked_set))
    dsel = np.isin(det["color"], list(tracked_set))
    truth = truth.select(tsel)
    det = det.select(dsel)
    tg = _groups(truth["frame"], truth["color"])
    dg = _groups(det["frame"], det["color"])
    n_required = int(np.sum(truth["visible"] >= min_visible))
    hits = ignored = 0
    errs = []
    for key, drows in dg.items():
        trows = tg.get(key)
        if trows is None:
            continue
        a1, a2 = _xy(truth, trows)
        b1, b2 = _xy(det, drows)
        ia, ib, d = match_rods(a1, a2, b1, b2, gate=gate)
        vis = truth["visible"][trows[ia]] >= min_visible
        hits += int(vis.sum())
        ignored += int((~vis).sum())
        errs.append(d[vis])
    err = np.concatenate(errs) if errs else np.zeros(0)
    n_det = len(det)
    med, p95 = _percentiles(err)
    return DetectionMetrics(
        recall=hits / n_required if n_required else float("nan"),
        precision=hits / (n_det - ignored) if n_det - ignored > 0 else float("nan"),
        err_median=med, err_p95=p95, n_truth=n_required, n_detections=n_det, n_matched=hits,
    )


# --------------------------------------------------------------------------------------------------------
# 3D
# --------------------------------------------------------------------------------------------------------
def truth_endpoints(states: Table, lengths: np.ndarray | Mapping[int, float]) -> tuple[np.ndarray, np.ndarray]:
    """Tip endpoints of truth rods.

    Parameters
    ----------
    states : Table
        ``/truth/states``: center (N, 3) m, axis (N, 3) unit, rodtype (N,) 1-based.
    lengths : (ntypes,) array or mapping rodtype → ℓ
        Tip-to-tip length of each rod type, m.

    Returns
    -------
    p1, p2 : (N, 3) float ndarray
        ``center ∓ ℓ/2 · axis``, m.
    """
    if isinstance(lengths, Mapping):
        ell = np.array([lengths[int(r)] for r in states["rodtype"]])
    else:
        ell = np.asarray(lengths, dtype=np.float64)[states["rodtype"].astype(int) - 1]
    half = (ell / 2)[:, None] * states["axis"]
    return states["center"] - half, states["center"] + half


@dataclass(frozen=True)
class ReconstructionMetrics:
    """3D endpoint errors of matched rods (m) and how many truth rods were matched."""

    err_median: float
    err_p95: float
    n_truth: int
    n_rods: int
    n_matched: int

    def as_dict(self) -> dict[str, float]:
        """Plain dict; errors also in mm (``err_median_mm``, ``err_p95_mm``)."""
        d = asdict(self)
        d["err_median_mm"] = self.err_median * 1e3
        d["err_p95_mm"] = self.err_p95 * 1e3
        return d


def _truth_rods(states: Table, lengths, tracked) -> Table:
    sel = np.isin(states["color"], list(tracked)) if tracked is not None else np.ones(len(states), bool)
    s = states.select(sel)
    p1, p2 = truth_endpoints(s, lengths)
    return Table({"frame": s["frame"], "color": s["color"], "particle": s["particle"], "p1": p1, "p2": p2})


def reconstruction_metrics(rods: Table, states: Table, lengths, *, tracked=None,
                           gate: float = 5e-3) -> ReconstructionMetrics:
    """Symmetric 3D endpoint error of reconstructed rods against truth, per frame and colour.

    Parameters
    ----------
    rods : Table
        ``/rods`` (frame, color, p1, p2 m); rows with NaN endpoints (single-view) are ignored.
    states : Table
        ``/truth/states``.
    lengths : (ntypes,) array or mapping
        Rod-type lengths ℓ, m.
    tracked : sequence of int, optional
        Palette indices that count (default all in `states`).
    gate : float
        Largest distance of a match, m.
    """
    tr = _truth_rods(states, lengths, tracked)
    ok = np.all(np.isfinite(rods["p1"]), axis=1) & np.all(np.isfinite(rods["p2"]), axis=1)
    if tracked is not None:
        ok &= np.isin(rods["color"], list(tracked))
    rd = rods.select(ok)
    tg = _groups(tr["frame"], tr["color"])
    errs = []
    for key, rrows in _groups(rd["frame"], rd["color"]).items():
        trows = tg.get(key)
        if trows is None:
            continue
        _, _, d = match_rods(tr["p1"][trows], tr["p2"][trows], rd["p1"][rrows], rd["p2"][rrows], gate=gate)
        errs.append(d)
    err = np.concatenate(errs) if errs else np.zeros(0)
    med, p95 = _percentiles(err)
    return ReconstructionMetrics(med, p95, len(tr), len(rd), len(err))


# --------------------------------------------------------------------------------------------------------
# tracking
# --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrackingMetrics:
    """Identity metrics over a drop."""

    idf1: float
    mota: float
    id_switches: int
    n_truth: int
    n_hypotheses: int
    false_negatives: int
    false_positives: int
    #: track id → truth particle id of the IDF1 assignment (tracks matched to no truth rod are absent)
    track_to_truth: dict[int, int] = field(default_factory=dict, compare=False, repr=False)

    def as_dict(self) -> dict[str, float]:
        """Plain dict without the id map."""
        d = asdict(self)
        d.pop("track_to_truth")
        return d


def track_truth_matches(rods: Table, states: Table, lengths, *, tracked=None,
                        gate: float = 2e-3) -> tuple[Table, Table, dict[tuple, np.ndarray]]:
    """Per frame and colour, the Hungarian matches of tracked 3D rods to truth rods within `gate`.

    Returns
    -------
    truth : Table
        The truth rods considered (frame, color, particle, p1, p2).
    hyp : Table
        The tracked rods considered (rows of `rods` with particle ≥ 0 and finite endpoints).
    pairs : dict
        (frame, color) → (K, 2) int array of [row in truth, row in hyp] matched pairs.
    """
    tr = _truth_rods(states, lengths, tracked)
    ok = (rods["particle"] >= 0) & np.all(np.isfinite(rods["p1"]), axis=1) & np.all(np.isfinite(rods["p2"]), axis=1)
    if tracked is not None:
        ok &= np.isin(rods["color"], list(tracked))
    hyp = rods.select(ok)
    tg = _groups(tr["frame"], tr["color"])
    pairs: dict[tuple, np.ndarray] = {}
    for key, hrows in _groups(hyp["frame"], hyp["color"]).items():
        trows = tg.get(key)
        if trows is None:
            continue
        ia, ib, _ = match_rods(tr["p1"][trows], tr["p2"][trows], hyp["p1"][hrows], hyp["p2"][hrows], gate=gate)
        pairs[key] = np.column_stack([trows[ia], hrows[ib]])
    return tr, hyp, pairs


def tracking_metrics(rods: Table, states: Table, lengths, *, tracked=None, gate: float = 2e-3) -> TrackingMetrics:
    """IDF1, MOTA and identity switches of tracked rods against truth identities.

    Parameters
    ----------
    rods : Table
        ``/rods`` after linking (particle = track id ≥ 0).
    states : Table
        ``/truth/states``.
    lengths : (ntypes,) array or mapping
        Rod-type lengths ℓ, m.
    tracked : sequence of int, optional
        Palette indices that count.
    gate : float
        Largest symmetric endpoint distance of a match, m (2 mm).

    Notes
    -----
    MOTA = 1 − (FN + FP + IDSW) / GT over all frames, with the per-frame Hungarian matches; an identity
    switch is a truth rod whose matched track differs from the track it was last matched to. IDF1 =
    2 IDTP / (GT + hypotheses), with IDTP from the one-to-one assignment of truth ids to track ids that
    maximises the number of frames in which they are matched (Ristani et al. 2016; per-frame matches as the
    co-occurrence criterion).
    """
    tr, hyp, pairs = track_truth_matches(rods, states, lengths, tracked=tracked, gate=gate)
    all_pairs = np.concatenate(list(pairs.values())) if pairs else np.zeros((0, 2), int)
    t_ids = tr["particle"][all_pairs[:, 0]]
    h_ids = hyp["particle"][all_pairs[:, 1]]
    frames = tr["frame"][all_pairs[:, 0]]
    # identity switches along each truth rod, in frame order
    order = np.lexsort((frames, t_ids))
    ts, hs = t_ids[order], h_ids[order]
    switches = int(np.sum((ts[1:] == ts[:-1]) & (hs[1:] != hs[:-1])))
    n_gt, n_hyp, n_match = len(tr), len(hyp), len(all_pairs)
    fn, fp = n_gt - n_match, n_hyp - n_match
    mota = 1.0 - (fn + fp + switches) / n_gt if n_gt else float("nan")
    # IDF1: global truth-id ↔ track-id assignment on co-occurrence counts
    tu, ti = np.unique(t_ids, return_inverse=True)
    hu, hi = np.unique(h_ids, return_inverse=True)
    counts = np.zeros((len(tu), len(hu)))
    np.add.at(counts, (ti.ravel(), hi.ravel()), 1)
    mapping: dict[int, int] = {}
    idtp = 0.0
    if counts.size:
        r, c = linear_sum_assignment(-counts)
        keep = counts[r, c] > 0
        idtp = float(counts[r[keep], c[keep]].sum())
        mapping = {int(hu[j]): int(tu[i]) for i, j in zip(r[keep], c[keep], strict=True)}
    idf1 = 2 * idtp / (n_gt + n_hyp) if n_gt + n_hyp else float("nan")
    return TrackingMetrics(idf1, mota, switches, n_gt, n_hyp, fn, fp, mapping)


# --------------------------------------------------------------------------------------------------------
# velocity
# --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VelocityMetrics:
    """Relative RMSE of fitted velocities (dimensionless)."""

    velocity_rmse: float
    omega_rmse: float
    n: int
    mean_speed: float
    mean_omega: float

    def as_dict(self) -> dict[str, float]:
        """Plain dict."""
        return asdict(self)


def collision_frames(events: Table, *, tol_frames: float = 2.0) -> np.ndarray:
    """The (frame, particle) pairs within ±`tol_frames` of each true collision of a particle, rounded outwards.

    Parameters
    ----------
    events : Table
        `truth_events` output: frame (float), particle.
    tol_frames : float
        Half-width, frames.

    Returns
    -------
    (M, 2) int64 ndarray
        For `velocity_metrics(..., exclude=)`: the issue's velocity error leaves these frames out, where a fit
        with sub-frame kinks is not meant to follow the impulse.
    """
    rows = [(f, int(p)) for f0, p in zip(events["frame"], events["particle"], strict=True)
            for f in range(int(np.floor(f0 - tol_frames)), int(np.ceil(f0 + tol_frames)) + 1)]
    return np.array(rows, dtype=np.int64).reshape(-1, 2)


def velocity_metrics(fit: Table, states: Table, track_to_truth: Mapping[int, int], *,
                     exclude: np.ndarray | None = None) -> VelocityMetrics:
    """RMSE of the fitted centre velocity and perpendicular angular velocity against truth.

    Parameters
    ----------
    fit : Table
        ``/fit``: frame, particle (track id), velocity (N, 3) m/s, omega (N, 3) rad/s.
    states : Table
        ``/truth/states``.
    track_to_truth : mapping
        Track id → truth particle id (`TrackingMetrics.track_to_truth`).
    exclude : (M, 2) int ndarray, optional
        (frame, truth particle) pairs to leave out (e.g. ±2 frames around true collisions).

    Returns
    -------
    VelocityMetrics
        ``sqrt(mean |v_fit − v_true|²) / mean |v_true|`` over the fitted rows of mapped tracks, and the same
        for ω⊥ = ω − (ω·u) u.
    """
    tid = np.array([track_to_truth.get(int(p), -1) for p in fit["particle"]], dtype=np.int64)
    keep = tid >= 0
    key_s = states["frame"].astype(np.int64) * 1_000_003 + states["particle"].astype(np.int64)
    key_f = fit["frame"].astype(np.int64) * 1_000_003 + tid
    if exclude is not None and len(exclude):
        ex = np.asarray(exclude, dtype=np.int64)
        keep &= ~np.isin(key_f, ex[:, 0] * 1_000_003 + ex[:, 1])
    order = np.argsort(key_s)
    pos = np.searchsorted(key_s[order], key_f)
    pos = np.clip(pos, 0, len(order) - 1)
    found = keep & (key_s[order][pos] == key_f)
    rows_f = np.flatnonzero(found)
    rows_s = order[pos[found]]
    v_fit = fit["velocity"][rows_f]
    v_true = states["velocity"][rows_s]
    ok = np.all(np.isfinite(v_fit), axis=1)
    v_fit, v_true = v_fit[ok], v_true[ok]
    u = states["axis"][rows_s][ok]
    w_true = states["omega"][rows_s][ok]
    w_perp = w_true - np.sum(w_true * u, axis=1, keepdims=True) * u
    w_fit = fit["omega"][rows_f][ok]
    w_ok = np.all(np.isfinite(w_fit), axis=1)
    n = len(v_fit)
    if n == 0:
        return VelocityMetrics(float("nan"), float("nan"), 0, float("nan"), float("nan"))
    mean_speed = float(np.mean(np.linalg.norm(v_true, axis=1)))
    mean_omega = float(np.mean(np.linalg.norm(w_perp[w_ok], axis=1))) if w_ok.any() else float("nan")
    v_rmse = _ratio(float(np.sqrt(np.mean(np.sum((v_fit - v_true) ** 2, axis=1)))), mean_speed)
    w_rmse = (_ratio(float(np.sqrt(np.mean(np.sum((w_fit[w_ok] - w_perp[w_ok]) ** 2, axis=1)))), mean_omega)
              if w_ok.any() else float("nan"))
    return VelocityMetrics(v_rmse, w_rmse, n, mean_speed, mean_omega)


# --------------------------------------------------------------------------------------------------------
# collisions
# --------------------------------------------------------------------------------------------------------
def truth_events(collisions: Table, *, fps: float, particles: np.ndarray | None = None,
                 merge_frames: float = 2.0) -> Table:
    """Per-particle collision events from the simulator's contact starts.

    Parameters
    ----------
    collisions : Table
        ``/truth/collisions``: time (s, simulation time), i, j (j < 0: wall id).
    fps : float
        Frame rate, Hz (frame = time · fps).
    particles : (K,) int ndarray, optional
        Keep events of these particles only (the tracked ones).
    merge_frames : float
        Contacts of one particle with the same partner closer than this many frames count once (a "double
        collision" with a wall, a contact that breaks and re-forms).

    Returns
    -------
    Table
        time, frame (float), particle, kind (0 particle, 1 wall), partner — sorted by particle and time.
    """
    t = np.asarray(collisions["time"], dtype=np.float64)
    i = np.asarray(collisions["i"], dtype=np.int64)
    j = np.asarray(collisions["j"], dtype=np.int64)
    pp = j >= 0
    time = np.concatenate([t, t[pp]])
    part = np.concatenate([i, j[pp]])
    partner = np.concatenate([j, i[pp]])
    if particles is not None:
        keep = np.isin(part, np.asarray(particles))
        time, part, partner = time[keep], part[keep], partner[keep]
    order = np.lexsort((time, partner, part))
    time, part, partner = time[order], part[order], partner[order]
    frame = time * fps
    same = np.zeros(len(time), bool)
    if len(time) > 1:
        same[1:] = (part[1:] == part[:-1]) & (partner[1:] == partner[:-1]) & (np.diff(frame) < merge_frames)
    keep = ~same
    ev = Table({"time": time[keep], "frame": frame[keep], "particle": part[keep],
                "kind": (partner[keep] < 0).astype(np.int8), "partner": partner[keep]})
    return ev.sort("particle", "time")


@dataclass(frozen=True)
class CollisionMetrics:
    """Precision, recall and F1 of detected collisions, per kind, and the wall/particle confusion."""

    particle_precision: float
    particle_recall: float
    particle_f1: float
    wall_precision: float
    wall_recall: float
    wall_f1: float
    confusion: float
    n_truth_particle: int
    n_truth_wall: int
    n_detected_particle: int
    n_detected_wall: int

    def as_dict(self) -> dict[str, float]:
        """Plain dict."""
        return asdict(self)


def _match_times(a: np.ndarray, b: np.ndarray, tol: float) -> int:
    """Largest one-to-one matching of sorted event frames a and b with |a − b| ≤ tol (greedy in time order
    is optimal for interval matching on a line).
    """
    i = j = n = 0
    while i < len(a) and j < len(b):
        if abs(a[i] - b[j]) <= tol:
            n += 1
            i += 1
            j += 1
        elif a[i] < b[j]:
            i += 1
        else:
            j += 1
    return n


def _prf(tp: int, n_det: int, n_truth: int) -> tuple[float, float, float]:
    p = tp / n_det if n_det else float("nan")
    r = tp / n_truth if n_truth else float("nan")
    f = 2 * tp / (n_det + n_truth) if n_det + n_truth else float("nan")
    return p, r, f


def collision_metrics(detected: Table, truth: Table, track_to_truth: Mapping[int, int], *,
                      tol_frames: float = 2.0, frames: tuple[float, float] | None = None) -> CollisionMetrics:
    """Match detected collision events to truth events of the same particle within ±`tol_frames`.

    Parameters
    ----------
    detected : Table
        ``/collisions``: frame (float), particle (track id), kind (0 particle, 1 wall).
    truth : Table
        Output of `truth_events` (frame, particle = truth id, kind).
    track_to_truth : mapping
        Track id → truth particle id; events of unmapped tracks are false positives.
    tol_frames : float
        Largest |Δframe| of a match.
    frames : (first, last), optional
        Only truth events in this frame range count (the range the tracks cover).

    Returns
    -------
    CollisionMetrics
        confusion = share of detected events that match a truth event of the other kind but none of their
        own kind.
    """
    tid = np.array([track_to_truth.get(int(p), -1) for p in detected["particle"]], dtype=np.int64)
    tv = truth
    if frames is not None:
        tv = truth.select((truth["frame"] >= frames[0]) & (truth["frame"] <= frames[1]))
    tg = _groups(tv["particle"], tv["kind"])
    tp = {0: 0, 1: 0}
    n_det = {k: int(np.sum(detected["kind"] == k)) for k in (0, 1)}
    n_truth = {k: int(np.sum(tv["kind"] == k)) for k in (0, 1)}
    confused = 0
    dg = _groups(tid, np.asarray(detected["kind"], dtype=np.int64))
    for (pid, kind), rows in dg.items():
        if pid < 0:
            continue
        a = np.sort(np.asarray(detected["frame"][rows], dtype=np.float64))
        own = tg.get((pid, kind))
        b = np.sort(tv["frame"][own]) if own is not None else np.zeros(0)
        m = _match_times(a, b, tol_frames)
        tp[kind] += m
        other = tg.get((pid, 1 - kind))
        if other is not None and m < len(a):
            # events of this kind that found no partner of their own kind but one of the other kind
            unmatched = [x for x in a if not np.any(np.abs(b - x) <= tol_frames)]
            confused += _match_times(np.array(unmatched), np.sort(tv["frame"][other]), tol_frames)
    pp, pr, pf = _prf(tp[0], n_det[0], n_truth[0])
    wp, wr, wf = _prf(tp[1], n_det[1], n_truth[1])
    total = n_det[0] + n_det[1]
    return CollisionMetrics(pp, pr, pf, wp, wr, wf, confused / total if total else float("nan"),
                            n_truth[0], n_truth[1], n_det[0], n_det[1])


# --------------------------------------------------------------------------------------------------------
# physics and the whole evaluation
# --------------------------------------------------------------------------------------------------------
def _rel(measured: float, truth: float) -> float:
    return (measured - truth) / truth if np.isfinite(truth) and truth != 0 else float("nan")


def physics_metrics(measured, truth, *, truth_all=None) -> dict:
    """Haff times and energy ratios of a measured analysis against the truth analysis.

    Parameters
    ----------
    measured, truth : tracker.analysis.Analysis
        Analyses of the measured data and of the truth (best of the same, tracked rods).
    truth_all : tracker.analysis.Analysis, optional
        Truth of every rod in the box, reported beside for reference.

    Returns
    -------
    dict
        ``haff_tau`` and ``haff_e0``: rod-type name → energy kind (total, trans, rot) → {measured, truth,
        rel_error[, truth_all]}; ``E1_E2``, ``ET1_ET2``, ``ER1_ER2``: {measured, truth, rel_error[, truth_all]}
        (means over the cooling window).
    """
    out: dict = {"haff_tau": {}, "haff_e0": {}}
    names = {i + 1: r.name for i, r in enumerate(truth.experiment.rod_types)}
    for (rt, kind), tf in truth.haff.items():
        mf = measured.haff.get((rt, kind))
        m_tau = mf.tau if mf is not None else float("nan")
        m_e0 = mf.e0 if mf is not None else float("nan")
        d_tau = {"measured": m_tau, "truth": tf.tau, "rel_error": _rel(m_tau, tf.tau)}
        d_e0 = {"measured": m_e0, "truth": tf.e0, "rel_error": _rel(m_e0, tf.e0)}
        if truth_all is not None and (rt, kind) in truth_all.haff:
            d_tau["truth_all"] = truth_all.haff[(rt, kind)].tau
            d_e0["truth_all"] = truth_all.haff[(rt, kind)].e0
        out["haff_tau"].setdefault(names[rt], {})[kind] = d_tau
        out["haff_e0"].setdefault(names[rt], {})[kind] = d_e0
    for kind, key in (("total", "E1_E2"), ("trans", "ET1_ET2"), ("rot", "ER1_ER2")):
        if kind not in truth.ratios:
            continue
        t_r = truth.ratios[kind]["mean"]
        m_r = measured.ratios[kind]["mean"] if kind in measured.ratios else float("nan")
        d = {"measured": m_r, "truth": t_r, "rel_error": _rel(m_r, t_r)}
        if truth_all is not None and kind in truth_all.ratios:
            d["truth_all"] = truth_all.ratios[kind]["mean"]
        out[key] = d
    return out


def _clean(o):
    """JSON-ready: dataclass dicts, numpy scalars → Python, NaN → None."""
    if isinstance(o, Mapping):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    if isinstance(o, np.integer | np.bool_):
        return o.item()
    if isinstance(o, float | np.floating):
        return float(o) if np.isfinite(o) else None
    return o


def evaluate_experiment(exp_path, truth_path=None, *, t_min: float = 0.2, tol_frames: float = 2.0) -> dict:
    """Every metric of DESIGN.md of a processed drop against the simulator's truth.

    Parameters
    ----------
    exp_path : path-like
        The processed experiment file (``/detections/<cam>``, ``/rods``, ``/fit``, ``/collisions`` — whichever
        exist).
    truth_path : path-like, optional
        The simulated file with ``/truth``; default `exp_path`.
    t_min : float
        Haff fit window start, s.
    tol_frames : float
        Collision match tolerance, frames; also the half-width of the frames around true collisions that the
        velocity errors away from collisions leave out.

    Returns
    -------
    dict (JSON-ready, NaN → None)
        ``files``; ``detection`` (camera → recall, precision, err_median, err_p95 px, counts);
        ``reconstruction`` (err_median_mm, err_p95_mm, counts); ``tracking`` (idf1, mota, id_switches, …);
        ``velocity`` (velocity_rmse, omega_rmse relative, over every fitted row; with ``/truth/collisions``
        also velocity_rmse_away, omega_rmse_away, n_away: the same without the rows within ±`tol_frames` of
        a true collision of the rod, `collision_frames`); ``collisions`` (particle_/wall_ precision,
        recall, f1, confusion, counts); ``physics`` (`physics_metrics`); ``skipped``: section → why.

    Raises
    ------
    StoreError
        A file is missing, not an experiment file, or the truth file has no ``/truth/states``.
    """
    from tracker import store
    from tracker.analysis import analyze_file

    truth_path = exp_path if truth_path is None else truth_path
    if not store.has_group(truth_path, "truth/states"):
        raise store.StoreError(f"{truth_path}: has no /truth/states (a simulated file is needed as --truth)")
    exp = store.read_experiment(truth_path)
    tracked = exp.palette.tracked
    lengths = np.array([r.length for r in exp.rod_types])
    states = store.read_table(truth_path, "truth/states")
    tables = set(store.list_tables(exp_path))
    res: dict = {"files": {"exp": str(exp_path), "truth": str(truth_path)}}
    skipped: dict[str, str] = {}

    # detection, per camera
    color_of = dict(zip(states["particle"].tolist(), states["color"].tolist(), strict=True))
    det: dict = {}
    for cam in exp.cameras:
        if f"detections/{cam}" not in tables:
            continue
        if not store.has_group(truth_path, f"truth/detections/{cam}"):
            skipped[f"detection.{cam}"] = f"no /truth/detections/{cam} (render the drop)"
            continue
        td = store.read_table(truth_path, f"truth/detections/{cam}")
        if "color" not in td:
            td["color"] = np.array([color_of.get(int(p), -1) for p in td["particle"]], dtype=np.int16)
        det[cam] = detection_metrics(td, store.read_table(exp_path, f"detections/{cam}"), tracked=tracked).as_dict()
    if det:
        res["detection"] = det
    else:
        skipped.setdefault("detection", "no /detections in the experiment file")

    mapping: dict[int, int] | None = None
    if "rods" in tables:
        rods = store.read_table(exp_path, "rods")
        res["reconstruction"] = reconstruction_metrics(rods, states, lengths, tracked=tracked).as_dict()
        if np.any(rods["particle"] >= 0):
            tm = tracking_metrics(rods, states, lengths, tracked=tracked)
            res["tracking"] = tm.as_dict()
            mapping = tm.track_to_truth
        else:
            skipped["tracking"] = "/rods is not linked (run `rodtrack track`)"
    else:
        skipped["reconstruction"] = skipped["tracking"] = "no /rods in the experiment file"

    if "fit" in tables and mapping is not None:
        fit = store.read_table(exp_path, "fit")
        res["velocity"] = velocity_metrics(fit, states, mapping).as_dict()
        if store.has_group(truth_path, "truth/collisions"):
            tracked_ids = np.unique(states["particle"][np.isin(states["color"], tracked)])
            tev = truth_events(store.read_table(truth_path, "truth/collisions"), fps=exp.fps, particles=tracked_ids)
            # the same errors away from the collisions (±tol_frames of each true one left out)
            away = velocity_metrics(fit, states, mapping, exclude=collision_frames(tev, tol_frames=tol_frames))
            res["velocity"].update(velocity_rmse_away=away.velocity_rmse, omega_rmse_away=away.omega_rmse,
                                   n_away=away.n)
        if "collisions" in tables and store.has_group(truth_path, "truth/collisions"):
            frames = (float(fit["frame"].min()), float(fit["frame"].max())) if len(fit) else None
            res["collisions"] = collision_metrics(store.read_table(exp_path, "collisions"), tev, mapping,
                                                  tol_frames=tol_frames, frames=frames).as_dict()
        else:
            skipped["collisions"] = "no /collisions in the experiment file or no /truth/collisions"
        measured = analyze_file(exp_path, t_min=t_min, n_boot=0)
        truth_seen = analyze_file(truth_path, truth=True, tracked_only=True, t_min=t_min, n_boot=0)
        truth_all = analyze_file(truth_path, truth=True, t_min=t_min, n_boot=0)
        res["physics"] = physics_metrics(measured, truth_seen, truth_all=truth_all)
    else:
        why = "no /fit in the experiment file" if "fit" not in tables else "no tracks to map to truth"
        for k in ("velocity", "collisions", "physics"):
            skipped.setdefault(k, why)
    res["skipped"] = skipped
    return _clean(res)
