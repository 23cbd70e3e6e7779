"""Physics of a drop: energies per degree of freedom, Haff fits, collision statistics, mean free paths.

The same code analyses measured data (``/fit`` + ``/collisions``) and the simulator's truth
(``/truth/states`` + ``/truth/collisions``); PHYSICS.md "Observables and formulas" is the method and
Puzyrev, Trittel, Harth, Stannarius, *Cooling of a granular gas mixture in microgravity* (npj Microgravity
2024) the reference.

Conventions
-----------
- A *component* is one rod type of the mixture (1-based ``rodtype``).
- Time ``t = (frame − cooling_start_frame) / fps``: t = 0 at the start of free cooling.
- Energies are mean kinetic energies *per particle*, in J. Per degree of freedom (DOF): ``x``, ``y``, ``z``
  (translation, m v_k²/2), ``rot_perp`` (one of the two short axes: J⊥ |ω⊥|²/4) and ``rot_par`` (the long
  axis, J∥ ω∥²/2; cameras cannot see it, so it is NaN for measured data). Per particle: ``trans``
  (x + y + z), ``rot`` (the observed rotation, both short axes) and ``total`` (the *observed* total,
  trans + rot, without rot_par); ``all`` adds rot_par where it is known.
- Haff's law E(t) = E0 / (1 + t/τ)² is fitted for t > t_min (0.2 s) by iteratively reweighted least squares
  with variance ∝ E²/n (a Gamma quasi-likelihood: the relative scatter of a mean over n particles is the
  same at every energy); its errors come from the fit covariance (scaled by the residual dispersion) and
  from a bootstrap over particles (whole trajectories resampled, so the correlation of one particle's
  energy from frame to frame is kept — the covariance error is too small when frames are correlated).

Examples
--------
>>> import numpy as np
>>> t = np.linspace(0, 5, 501)
>>> fit = fit_haff(t, haff_energy(t, 1e-7, 1.5), t_min=0.2)
>>> round(fit.tau, 6), round(fit.e0 * 1e7, 6)
(1.5, 1.0)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from tracker.config import Box, Experiment, RodType
from tracker.store import Table

__all__ = [
    "DOF_KINDS",
    "PARTICLE_KINDS",
    "Analysis",
    "CollisionFit",
    "ComponentEnergies",
    "HaffFit",
    "analyze",
    "analyze_file",
    "collision_frequencies",
    "component_energies",
    "cross_section",
    "energy_ratio",
    "fit_collisions",
    "fit_haff",
    "haff_energy",
    "mean_free_path",
    "particle_energies",
    "wall_free_path",
]

#: Energy kinds per degree of freedom.
DOF_KINDS = ("x", "y", "z", "rot_perp", "rot_par")
#: Energy kinds per particle (sums over degrees of freedom); ``total`` is the observed total.
PARTICLE_KINDS = ("trans", "rot", "total", "all")
#: The kinds that are fitted with Haff's law and bootstrapped.
FIT_KINDS = ("total", "trans", "rot")
_KINDS = DOF_KINDS + PARTICLE_KINDS

T_MIN = 0.2
# measured tracks seen (/rods rows with 3D endpoints) for this long or less (s) are left out of the analysis
# (`analyze_file`)
MIN_TRACK_TIME = 0.1


class AnalysisError(ValueError):
    """Input the analysis cannot use; the message names the parameter or table and the rule."""


def _check(cond: bool, where: str, rule: str) -> None:
    if not cond:
        raise AnalysisError(f"{where}: {rule}")


# --------------------------------------------------------------------------------------------------------
# energies
# --------------------------------------------------------------------------------------------------------
def particle_energies(velocity: np.ndarray, omega: np.ndarray, axis: np.ndarray, rodtype: np.ndarray,
                      rod_types: Sequence[RodType], *, spin_known: bool) -> dict[str, np.ndarray]:
    """Kinetic energy of each row (one particle in one frame) per degree of freedom.

    Parameters
    ----------
    velocity : (N, 3) float ndarray
        Centre velocity, world frame, m/s.
    omega : (N, 3) float ndarray
        Angular velocity, world frame, rad/s. For measured data only its part perpendicular to the axis
        is meaningful; it is projected onto the plane perpendicular to `axis` either way.
    axis : (N, 3) float ndarray
        Long axis (normalised here).
    rodtype : (N,) int ndarray
        1-based rod type.
    rod_types : sequence of RodType
        Masses and moments of inertia.
    spin_known : bool
        Whether `omega` includes the spin about the long axis (truth); otherwise ``rot_par`` is NaN.

    Returns
    -------
    dict of (N,) float ndarray, J
        ``x``, ``y``, ``z`` (m v_k²/2), ``rot_perp`` (J⊥ |ω⊥|²/4, per short axis), ``rot_par`` (J∥ ω∥²/2),
        ``trans``, ``rot`` (= 2 rot_perp), ``total`` (trans + rot), ``all`` (total + rot_par).
    """
    v = np.asarray(velocity, dtype=np.float64)
    w = np.asarray(omega, dtype=np.float64)
    u = np.asarray(axis, dtype=np.float64)
    rt = np.asarray(rodtype, dtype=np.int64)
    n = len(rt)
    for name, a in (("velocity", v), ("omega", w), ("axis", u)):
        _check(a.shape == (n, 3), name, f"must have shape ({n}, 3), got {a.shape}")
    _check(bool(np.all((rt >= 1) & (rt <= len(rod_types)))), "rodtype",
           f"must be 1-based indices into {len(rod_types)} rod types")
    mass = np.array([r.mass for r in rod_types])[rt - 1]
    j_perp = np.array([r.J_perp for r in rod_types])[rt - 1]
    j_par = np.array([r.J_par for r in rod_types])[rt - 1]
    norm = np.linalg.norm(u, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = u / norm
    w_par = np.sum(w * u, axis=1)
    w_perp = w - w_par[:, None] * u
    out = {
        "x": 0.5 * mass * v[:, 0] ** 2,
        "y": 0.5 * mass * v[:, 1] ** 2,
        "z": 0.5 * mass * v[:, 2] ** 2,
        "rot_perp": 0.25 * j_perp * np.sum(w_perp**2, axis=1),
        "rot_par": 0.5 * j_par * w_par**2 if spin_known else np.full(n, np.nan),
    }
    out["trans"] = out["x"] + out["y"] + out["z"]
    out["rot"] = 2.0 * out["rot_perp"]
    out["total"] = out["trans"] + out["rot"]
    out["all"] = out["total"] + out["rot_par"]
    return out


@dataclass
class ComponentEnergies:
    """Per-particle energies of one component as particle × frame matrices, and their ensemble means.

    Attributes
    ----------
    rodtype : int
        1-based rod type.
    name : str
        Rod-type name.
    particles : (P,) int ndarray
        Particle (or track) ids, the rows of the matrices.
    frames : (F,) int ndarray
        Frames, the columns (shared by every component of an analysis).
    t : (F,) float ndarray
        Time since the start of cooling, s.
    values : dict of (P, F) float ndarray
        Energy per kind (`DOF_KINDS`, `PARTICLE_KINDS`), J; NaN where the particle is not seen.
    speed : (P, F) float ndarray
        |v|, m/s; NaN where not seen.
    """

    rodtype: int
    name: str
    particles: np.ndarray
    frames: np.ndarray
    t: np.ndarray
    values: dict[str, np.ndarray]
    speed: np.ndarray

    def count(self, kind: str = "total") -> np.ndarray:
        """(F,) number of particles with a finite `kind` energy in each frame."""
        return np.sum(np.isfinite(self.values[kind]), axis=0)

    def mean(self, kind: str) -> np.ndarray:
        """(F,) mean energy per particle of `kind`, J (NaN where no particle is seen)."""
        return _col_mean(self.values[kind])

    def sem(self, kind: str) -> np.ndarray:
        """(F,) ensemble error of `mean`: sample standard deviation / √n, J (NaN where n < 2)."""
        return _col_sem(self.values[kind])

    def mean_speed(self) -> np.ndarray:
        """(F,) mean speed v̄, m/s."""
        return _col_mean(self.speed)


def _col_mean(m: np.ndarray) -> np.ndarray:
    ok = np.isfinite(m)
    n = ok.sum(axis=0)
    s = np.where(ok, m, 0.0).sum(axis=0)
    return np.divide(s, n, out=np.full(m.shape[1], np.nan), where=n > 0)


def _col_sem(m: np.ndarray) -> np.ndarray:
    ok = np.isfinite(m)
    n = ok.sum(axis=0)
    mu = _col_mean(m)
    d = np.where(ok, m - mu, 0.0)
    var = np.divide((d**2).sum(axis=0), n - 1, out=np.full(m.shape[1], np.nan), where=n > 1)
    return np.sqrt(var / np.maximum(n, 1))


def component_energies(frame: np.ndarray, particle: np.ndarray, rodtype: np.ndarray,
                       energies: Mapping[str, np.ndarray], speed: np.ndarray, *, experiment: Experiment,
                       frames: np.ndarray | None = None) -> list[ComponentEnergies]:
    """Arrange per-row energies into particle × frame matrices, one per component present.

    Parameters
    ----------
    frame, particle, rodtype : (N,) int ndarray
        One row per particle and frame (a particle appears at most once per frame).
    energies : dict of (N,) float ndarray
        Output of `particle_energies`, J.
    speed : (N,) float ndarray
        |v| per row, m/s.
    experiment : Experiment
        Rod-type names and the frame → time conversion.
    frames : (F,) int ndarray, optional
        The frame axis; default every frame in `frame`.

    Returns
    -------
    list of ComponentEnergies
        In rod-type order.

    Raises
    ------
    AnalysisError
        A particle appears twice in one frame.
    """
    frame = np.asarray(frame, dtype=np.int64)
    particle = np.asarray(particle, dtype=np.int64)
    rodtype = np.asarray(rodtype, dtype=np.int64)
    frames = np.unique(frame) if frames is None else np.asarray(frames, dtype=np.int64)
    col = np.searchsorted(frames, frame)
    inside = (col < len(frames)) & (frames[np.minimum(col, len(frames) - 1)] == frame)
    t = np.asarray(experiment.frame_time(frames), dtype=np.float64)
    out = []
    for rt in sorted(set(rodtype[inside].tolist())):
        sel = inside & (rodtype == rt)
        ids, row = np.unique(particle[sel], return_inverse=True)
        row = row.ravel()
        c = col[sel]
        key = row * len(frames) + c
        _check(len(np.unique(key)) == len(key), "particles",
               f"a particle of rod type {rt} appears more than once in one frame")
        vals = {}
        for kind in _KINDS:
            m = np.full((len(ids), len(frames)), np.nan)
            m[row, c] = np.asarray(energies[kind], dtype=np.float64)[sel]
            vals[kind] = m
        sp = np.full((len(ids), len(frames)), np.nan)
        sp[row, c] = np.asarray(speed, dtype=np.float64)[sel]
        out.append(ComponentEnergies(rt, experiment.rod_types[rt - 1].name, ids, frames, t, vals, sp))
    return out


def energy_ratio(a: ComponentEnergies, b: ComponentEnergies, kind: str = "total") -> tuple[np.ndarray, np.ndarray]:
    """Per-frame ratio of the mean energies per particle of two components, with its ensemble error.

    Parameters
    ----------
    a, b : ComponentEnergies
        Numerator and denominator (the same frame axis).
    kind : str
        Energy kind (``total`` for E1/E2, ``trans`` for E_T1/E_T2, ``rot`` for E_R1/E_R2).

    Returns
    -------
    ratio, err : (F,) float ndarray
        ``mean_a / mean_b`` and ``ratio · sqrt((sem_a/mean_a)² + (sem_b/mean_b)²)`` (independent components).
    """
    ma, mb = a.mean(kind), b.mean(kind)
    sa, sb = a.sem(kind), b.sem(kind)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = ma / mb
        err = np.abs(r) * np.sqrt((sa / ma) ** 2 + (sb / mb) ** 2)
    return r, err


# --------------------------------------------------------------------------------------------------------
# Haff's law
# --------------------------------------------------------------------------------------------------------
def haff_energy(t: np.ndarray | float, e0: float, tau: float) -> np.ndarray:
    """Haff's law E(t) = E0 / (1 + t/τ)².

    Parameters
    ----------
    t : float or (F,) ndarray
        Time since the start of cooling, s.
    e0 : float
        Energy at t = 0, J.
    tau : float
        Haff time τ_H, s (referred to t = 0: τ_H(t0 + t) = τ_H(t0) + t).
    """
    return e0 / (1.0 + np.asarray(t, dtype=np.float64) / tau) ** 2


@dataclass(frozen=True)
class HaffFit:
    """A fit of Haff's law E(t) = E0 / (1 + t/τ)².

    Attributes
    ----------
    e0, tau : float
        Energy at t = 0 (J) and Haff time (s).
    e0_err, tau_err : float
        1σ errors from the fit covariance (scaled by the residual dispersion): right for independent
        scatter from frame to frame.
    e0_boot, tau_boot : float
        1σ errors from the bootstrap over particles (NaN without a bootstrap): right also when a particle's
        energy is correlated from frame to frame, as it is in a gas (use these).
    cov : (2, 2) list
        Covariance of (E0, τ), J², J·s, s².
    t_min, t_max : float
        The fitted window, s.
    n_points : int
        Frames fitted.
    dispersion : float
        Residual variance of the relative scatter, scaled by n: Σ n_k (E_k/Ê_k − 1)² / (K − 2).
    n_boot : int
        Bootstrap replicates that converged.
    ok : bool
        Whether the fit converged to a cooling (τ > 0) solution.
    message : str
        Why it failed, when it did.
    """

    e0: float
    tau: float
    e0_err: float
    tau_err: float
    e0_boot: float = float("nan")
    tau_boot: float = float("nan")
    cov: list = field(default_factory=lambda: [[float("nan")] * 2] * 2)
    t_min: float = T_MIN
    t_max: float = float("nan")
    n_points: int = 0
    dispersion: float = float("nan")
    n_boot: int = 0
    ok: bool = True
    message: str = ""

    def __call__(self, t: np.ndarray | float) -> np.ndarray:
        """The fitted E(t), J."""
        return haff_energy(t, self.e0, self.tau)

    @property
    def e0_sigma(self) -> float:
        """The error to quote for E0: the bootstrap one where available, else the covariance one."""
        return self.e0_boot if np.isfinite(self.e0_boot) else self.e0_err

    @property
    def tau_sigma(self) -> float:
        """The error to quote for τ: the bootstrap one where available, else the covariance one."""
        return self.tau_boot if np.isfinite(self.tau_boot) else self.tau_err

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-able)."""
        return asdict(self)

    @classmethod
    def failed(cls, message: str, *, t_min: float, t_max: float, n_points: int) -> HaffFit:
        """A fit that did not converge."""
        nan = float("nan")
        return cls(nan, nan, nan, nan, t_min=t_min, t_max=t_max, n_points=n_points, ok=False, message=message)


def _mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The product a @ b for the small products of fits and bootstraps, without BLAS: a threaded BLAS on a busy machine
    makes these many small products tens of times slower than a plain loop.
    """
    return np.einsum("ij,j->i" if b.ndim == 1 else "ij,jk->ik", a, b)


def _haff_irls(t: np.ndarray, e: np.ndarray, n: np.ndarray, a: np.ndarray, b: np.ndarray, *,
               iters: int = 100, tol: float = 1e-12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Iteratively reweighted Gauss–Newton fit of E = (a + b t)^-2 for B data sets at once.

    Parameters
    ----------
    t : (F,) float ndarray
    e : (B, F) float ndarray
        Energies (anything where n = 0).
    n : (B, F) float ndarray
        Particle counts (weights); 0 drops a point.
    a, b : (B,) float ndarray
        Start values (a = E0^-1/2, b = a/τ).

    Returns
    -------
    a, b : (B,) float ndarray
    ok : (B,) bool ndarray
        Converged with a > 0 and a + b t > 0 over the window.

    Notes
    -----
    With s = a + b t the model is m = s⁻², the weights n/m² = n s⁴ (variance ∝ m²/n) and the Jacobian
    dm/da = −2 s⁻³, dm/db = t dm/da, so the normal equations reduce to JᵀWJ = 4 Σ n s⁻² [1, t; t, t²] and
    JᵀW r = −2 Σ n s r [1, t]. The weights are the model's, refreshed every step (a Gamma quasi-likelihood).
    """
    a = a.astype(np.float64).copy()
    b = b.astype(np.float64).copy()
    n = np.asarray(n, dtype=np.float64)
    e = np.where(n > 0, e, 0.0)
    t2 = t * t
    used = np.any(n > 0, axis=0)
    t_lo, t_hi = (float(t[used].min()), float(t[used].max())) if used.any() else (0.0, 0.0)
    active = np.isfinite(a) & np.isfinite(b) & (a + b * t_lo > 0) & (a + b * t_hi > 0)
    done = np.zeros(len(a), bool)
    for _ in range(iters):
        s = a[:, None] + b[:, None] * t
        s = np.where(s > 0, s, 1.0)
        inv = 1.0 / s
        q = n * inv * inv
        a11, a12, a22 = 4 * q.sum(axis=1), 4 * _mm(q, t), 4 * _mm(q, t2)
        h = n * s * (e - inv * inv)
        g1, g2 = -2 * h.sum(axis=1), -2 * _mm(h, t)
        det = a11 * a22 - a12**2
        active &= det > 0
        with np.errstate(invalid="ignore", divide="ignore"):
            da = np.where(active, (a22 * g1 - a12 * g2) / det, 0.0)
            db = np.where(active, (a11 * g2 - a12 * g1) / det, 0.0)
        # halve steps that would make a + b t non-positive inside the window (it is linear in t: check the ends)
        for _half in range(40):
            viol = active & (((a + da) + (b + db) * t_lo <= 0) | ((a + da) + (b + db) * t_hi <= 0))
            if not viol.any():
                break
            da = np.where(viol, da / 2, da)
            db = np.where(viol, db / 2, db)
        a_new, b_new = a + da, b + db
        scale = np.maximum(np.abs(a_new), 1e-300)
        step = np.maximum(np.abs(da), np.abs(db) * max(abs(t_lo), abs(t_hi))) / scale
        a = np.where(active, a_new, a)
        b = np.where(active, b_new, b)
        done |= active & (step < tol)
        if np.all(done | ~active):
            break
    ok = done & active & (a > 0) & (a + b * t_lo > 0) & (a + b * t_hi > 0)
    return a, b, ok


def _start_values(t: np.ndarray, e: np.ndarray, n: np.ndarray) -> tuple[float, float]:
    """Weighted straight line through E^-1/2 = a + b t (exact for noise-free Haff data)."""
    ok = (n > 0) & (e > 0) & np.isfinite(e)
    if ok.sum() < 2:
        return float("nan"), float("nan")
    y = e[ok] ** -0.5
    w = n[ok] / y**2  # the relative error of y is half that of E, ∝ 1/√n
    tt = t[ok]
    sw, st, sy = w.sum(), (w * tt).sum(), (w * y).sum()
    stt, sty = (w * tt * tt).sum(), (w * tt * y).sum()
    det = sw * stt - st**2
    if det <= 0:
        return float("nan"), float("nan")
    b = (sw * sty - st * sy) / det
    a = (sy - b * st) / sw
    return float(a), float(b)


def _window(t: np.ndarray, t_min: float, t_max: float | None) -> np.ndarray:
    sel = t > t_min
    if t_max is not None:
        sel &= t <= t_max
    return sel


def fit_haff(t: np.ndarray, energy: np.ndarray, *, counts: np.ndarray | None = None, t_min: float = T_MIN,
             t_max: float | None = None) -> HaffFit:
    """Fit Haff's law E(t) = E0 / (1 + t/τ)² to a mean energy per particle.

    Parameters
    ----------
    t : (F,) float ndarray
        Time since the start of cooling, s.
    energy : (F,) float ndarray
        Mean energy per particle, J; NaN frames are skipped.
    counts : (F,) float ndarray, optional
        Particles averaged in each frame (weights: the relative scatter of a mean falls as 1/√n); default 1.
    t_min : float
        Fit only t > t_min, s (the first 0.2 s of cooling are too inhomogeneous).
    t_max : float, optional
        Fit only t ≤ t_max, s.

    Returns
    -------
    HaffFit
        With covariance errors (no bootstrap; see `fit_haff_particles`).

    Notes
    -----
    Iteratively reweighted least squares with variance ∝ E(t)²/n, the weights taken from the model (weights
    from the data would bias E0 low). The covariance is (Jᵀ W J)⁻¹ scaled by the residual dispersion,
    propagated from (a, b) = (E0^-1/2, E0^-1/2/τ) to (E0, τ).
    """
    t = np.asarray(t, dtype=np.float64)
    e = np.asarray(energy, dtype=np.float64)
    _check(t.ndim == 1 and e.shape == t.shape, "energy", f"must have the shape of t {t.shape}, got {e.shape}")
    n = np.ones_like(t) if counts is None else np.asarray(counts, dtype=np.float64)
    _check(n.shape == t.shape, "counts", f"must have the shape of t {t.shape}, got {n.shape}")
    _check(math.isfinite(t_min), "t_min", "must be finite")
    sel = _window(t, t_min, t_max) & np.isfinite(e) & (n > 0)
    tw, ew, nw = t[sel], e[sel], n[sel]
    t_hi = float(tw.max()) if len(tw) else float("nan")
    k = int(sel.sum())
    if k < 3:
        return HaffFit.failed(f"only {k} frames in the fit window t > {t_min:g} s", t_min=t_min, t_max=t_hi,
                              n_points=k)
    a0, b0 = _start_values(tw, ew, nw)
    a, b, ok = _haff_irls(tw, ew[None], nw[None], np.array([a0]), np.array([b0]))
    a, b = float(a[0]), float(b[0])
    if not ok[0]:
        return HaffFit.failed("the fit did not converge", t_min=t_min, t_max=t_hi, n_points=k)
    if b <= 0:
        return HaffFit.failed("the energy does not decay in the fit window (τ ≤ 0)", t_min=t_min, t_max=t_hi,
                              n_points=k)
    s = a + b * tw
    m = s**-2.0
    ja, jb = -2.0 * s**-3.0, -2.0 * tw * s**-3.0
    w = nw / m**2
    jtj = np.array([[np.sum(w * ja * ja), np.sum(w * ja * jb)], [np.sum(w * ja * jb), np.sum(w * jb * jb)]])
    disp = float(np.sum(nw * (ew / m - 1.0) ** 2) / (k - 2))
    cov_ab = disp * np.linalg.inv(jtj)
    e0, tau = a**-2.0, a / b
    g = np.array([[-2.0 * a**-3.0, 0.0], [1.0 / b, -a / b**2]])  # d(E0, τ)/d(a, b)
    cov = g @ cov_ab @ g.T
    return HaffFit(e0=float(e0), tau=float(tau), e0_err=float(np.sqrt(cov[0, 0])), tau_err=float(np.sqrt(cov[1, 1])),
                   cov=cov.tolist(), t_min=float(t_min), t_max=t_hi, n_points=k, dispersion=disp)


def _bootstrap_weights(n_particles: int, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """(B, P) multiplicities of a particle resampling with replacement."""
    idx = rng.integers(0, n_particles, size=(n_boot, n_particles))
    w = np.zeros((n_boot, n_particles))
    np.add.at(w, (np.repeat(np.arange(n_boot), n_particles), idx.ravel()), 1.0)
    return w


def _resampled_means(values: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, F) bootstrap means and counts of a (P, F) matrix with NaN for absent."""
    ok = np.isfinite(values)
    s = _mm(weights, np.where(ok, values, 0.0))
    c = _mm(weights, ok.astype(np.float64))
    return np.divide(s, c, out=np.full(s.shape, np.nan), where=c > 0), c


def fit_haff_particles(t: np.ndarray, values: np.ndarray, *, t_min: float = T_MIN, t_max: float | None = None,
                       n_boot: int = 200, seed: int = 0, weights: np.ndarray | None = None) -> HaffFit:
    """Fit Haff's law to the ensemble mean of per-particle energies, with a bootstrap over particles.

    Parameters
    ----------
    t : (F,) float ndarray
        Time since the start of cooling, s.
    values : (P, F) float ndarray
        Energy of each particle in each frame, J; NaN where the particle is not seen.
    t_min, t_max : float
        Fit window, s (see `fit_haff`).
    n_boot : int
        Bootstrap replicates (0: none).
    seed : int
        Seed of the resampling.
    weights : (n_boot, P) float ndarray, optional
        Resampling multiplicities to use instead of drawing them (to resample several energy kinds or
        components with the same particles).

    Returns
    -------
    HaffFit
        The fit of the ensemble mean with covariance errors, and bootstrap errors ``e0_boot``, ``tau_boot``
        (standard deviation of the replicate fits).
    """
    values = np.asarray(values, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    _check(values.ndim == 2 and values.shape[1] == len(t), "values", f"must have shape (P, {len(t)})")
    _check(isinstance(n_boot, int) and n_boot >= 0, "n_boot", "must be an integer >= 0")
    mean = _col_mean(values)
    count = np.isfinite(values).sum(axis=0).astype(np.float64)
    fit = fit_haff(t, mean, counts=count, t_min=t_min, t_max=t_max)
    if not fit.ok or n_boot == 0 or len(values) < 2:
        return fit
    if weights is None:
        weights = _bootstrap_weights(len(values), n_boot, np.random.default_rng(seed))
    sel = _window(t, t_min, t_max)
    eb, cb = _resampled_means(values[:, sel], weights)
    cb = np.where(np.isfinite(eb), cb, 0.0)
    a0 = np.full(len(eb), fit.e0**-0.5)
    b0 = a0 / fit.tau
    a, b, ok = _haff_irls(t[sel], eb, cb, a0, b0)
    ok &= b > 0
    if ok.sum() < 2:
        return fit
    e0b, taub = a[ok] ** -2.0, a[ok] / b[ok]
    return HaffFit(**{**fit.as_dict(), "e0_boot": float(np.std(e0b, ddof=1)), "tau_boot": float(np.std(taub, ddof=1)),
                      "n_boot": int(ok.sum())})


# --------------------------------------------------------------------------------------------------------
# collisions
# --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CollisionFit:
    """Cumulative collisions per particle, N_C(t) = C ln(1 + t/τ), for one component and kind.

    Attributes
    ----------
    c : float
        Prefactor C with τ fixed to the Haff time of the energy (`tau`), collisions per particle.
    c_err : float
        Poisson error of C (counting statistics only).
    c_boot : float
        Error of C from the bootstrap over particles (NaN without one).
    tau : float
        The τ used for C, s (the Haff time of the component's observed energy).
    c_free, tau_free, tau_free_err : float
        C and τ fitted together (Poisson maximum likelihood), with the curvature error of τ.
    n_events : int
        Events in the fit window.
    t_min, t_max : float
        The window, s.
    rate, rate_err : float
        Mean collision frequency per particle over the window, 1/s, and its Poisson error.
    """

    c: float
    c_err: float
    c_boot: float
    tau: float
    c_free: float
    tau_free: float
    tau_free_err: float
    n_events: int
    t_min: float
    t_max: float
    rate: float
    rate_err: float

    def __call__(self, t: np.ndarray | float, *, free: bool = False, offset: float = 0.0) -> np.ndarray:
        """N_C(t) = offset + C [ln(1 + t/τ) − ln(1 + t_min/τ)] (the fit starts at t_min)."""
        c, tau = (self.c_free, self.tau_free) if free else (self.c, self.tau)
        t = np.asarray(t, dtype=np.float64)
        return offset + c * (np.log1p(t / tau) - math.log1p(self.t_min / tau))

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-able)."""
        return asdict(self)


def events_per_frame(event_frame: np.ndarray, event_row: np.ndarray, frames: np.ndarray,
                     n_rows: int) -> np.ndarray:
    """(P, F) count of events of each particle in each frame interval (frame − 1, frame].

    Parameters
    ----------
    event_frame : (M,) float ndarray
        Fractional frame of each event.
    event_row : (M,) int ndarray
        Row of the event's particle in the component's matrices (−1: not in the component).
    frames : (F,) int ndarray
        The frame axis (consecutive integers).
    n_rows : int
        Particles of the component.
    """
    k = np.ceil(np.asarray(event_frame, dtype=np.float64)).astype(np.int64)
    col = np.searchsorted(frames, k)
    ok = (event_row >= 0) & (col < len(frames))
    ok[ok] &= frames[col[ok]] == k[ok]
    out = np.zeros((n_rows, len(frames)))
    np.add.at(out, (event_row[ok], col[ok]), 1.0)
    return out


def _profile_tau(dg_fn, m: np.ndarray, n: np.ndarray) -> tuple[float, float, float]:
    """Poisson maximum likelihood of (C, τ) for counts m_k ~ Poisson(n_k C ΔG_k(τ)); τ on a log scale."""
    from scipy.optimize import minimize_scalar

    total = m.sum()

    def nll(log_tau: float) -> float:
        dg = dg_fn(math.exp(log_tau))
        mu = n * dg
        s = mu.sum()
        pos = m > 0
        return -(np.sum(m[pos] * np.log(mu[pos] / s)))

    res = minimize_scalar(nll, bounds=(math.log(1e-3), math.log(1e4)), method="bounded",
                          options={"xatol": 1e-8})
    lt = float(res.x)
    h = 1e-3
    curv = (nll(lt + h) - 2 * nll(lt) + nll(lt - h)) / h**2
    tau = math.exp(lt)
    c = total / float(np.sum(n * dg_fn(tau)))
    err = tau / math.sqrt(curv) if curv > 0 else float("nan")
    return c, tau, err


def fit_collisions(t: np.ndarray, events: np.ndarray, present: np.ndarray, *, tau: float, t_min: float = T_MIN,
                   t_max: float | None = None, n_boot: int = 200, seed: int = 0,
                   weights: np.ndarray | None = None) -> tuple[np.ndarray, CollisionFit]:
    """Cumulative collisions per particle and the fit N_C(t) = C ln(1 + t/τ).

    Parameters
    ----------
    t : (F,) float ndarray
        Time of each frame since the start of cooling, s (consecutive frames).
    events : (P, F) float ndarray
        Events of each particle in each frame interval (`events_per_frame`).
    present : (P, F) bool ndarray
        Whether the particle is seen (tracked) in the frame; only its events then count.
    tau : float
        Haff time for the fit of C, s (NaN: use the free fit's τ).
    t_min, t_max : float
        Fit window, s.
    n_boot, seed, weights
        Bootstrap over particles (see `fit_haff_particles`).

    Returns
    -------
    cumulative : (F,) float ndarray
        N_C(t) = Σ over frames 0 < t_k ≤ t of (events in frame k) / (particles seen in frame k); 0 before
        cooling.
    fit : CollisionFit

    Notes
    -----
    A particle's collisions form a Poisson process with rate ν(t) = C/(τ + t) when the energy follows Haff's
    law (ν ∝ v̄ ∝ 1/(1 + t/τ)). With n_k particles seen in frame k the expected count is n_k C ΔG_k,
    G = ln(1 + t/τ), so the maximum-likelihood C for a given τ is (events)/(Σ n_k ΔG_k).
    """
    t = np.asarray(t, dtype=np.float64)
    ev = np.where(present, events, 0.0)
    m_all = ev.sum(axis=0)
    n_all = present.sum(axis=0).astype(np.float64)
    per = np.divide(m_all, n_all, out=np.zeros(len(t)), where=n_all > 0)
    cumulative = np.cumsum(np.where(t > 0, per, 0.0))
    sel = _window(t, t_min, t_max)
    # frame intervals (t_{k-1}, t_k] inside the window: the first counts only from t_min
    idx = np.flatnonzero(sel)
    nan = float("nan")
    if len(idx) < 2:
        fit = CollisionFit(nan, nan, nan, tau, nan, nan, nan, 0, t_min, nan, nan, nan)
        return cumulative, fit
    t_prev = np.where(idx > 0, t[np.maximum(idx - 1, 0)], t[idx] - (t[1] - t[0] if len(t) > 1 else 0.0))
    t_lo = np.maximum(t_prev, t_min)
    t_hi = t[idx]
    m, n = m_all[idx], n_all[idx]

    def dg(tau_: float) -> np.ndarray:
        return np.log1p(t_hi / tau_) - np.log1p(t_lo / tau_)

    total = float(m.sum())
    exposure = float(np.sum(n * (t_hi - t_lo)))
    rate = total / exposure if exposure > 0 else nan
    rate_err = math.sqrt(total) / exposure if exposure > 0 else nan
    if total > 0:
        c_free, tau_free, tau_free_err = _profile_tau(dg, m, n)
    else:
        c_free, tau_free, tau_free_err = 0.0, nan, nan
    tau_c = tau if math.isfinite(tau) and tau > 0 else tau_free
    if not math.isfinite(tau_c):
        fit = CollisionFit(nan, nan, nan, tau_c, c_free, tau_free, tau_free_err, int(total), t_min,
                           float(t_hi[-1]), rate, rate_err)
        return cumulative, fit
    denom = float(np.sum(n * dg(tau_c)))
    c = total / denom if denom > 0 else nan
    c_err = math.sqrt(total) / denom if denom > 0 else nan
    c_boot = nan
    if n_boot > 0 and len(ev) > 1 and denom > 0:
        if weights is None:
            weights = _bootstrap_weights(len(ev), n_boot, np.random.default_rng(seed))
        mb = _mm(weights, ev[:, idx])
        nb = _mm(weights, present[:, idx].astype(np.float64))
        db = _mm(nb, dg(tau_c))
        cb = np.divide(mb.sum(axis=1), db, out=np.full(len(db), np.nan), where=db > 0)
        cb = cb[np.isfinite(cb)]
        if len(cb) > 1:
            c_boot = float(np.std(cb, ddof=1))
    fit = CollisionFit(c, c_err, c_boot, tau_c, c_free, tau_free, tau_free_err, int(total), float(t_min),
                       float(t_hi[-1]), rate, rate_err)
    return cumulative, fit


# --------------------------------------------------------------------------------------------------------
# mean free paths
# --------------------------------------------------------------------------------------------------------
def cross_section(length_i: float, length_j: float, diameter_i: float, diameter_j: float) -> float:
    """Collision cross section of two randomly oriented rods, m².

    σ_ij = π ℓ²/8 + ((3 + π)/4)(d_i + d_j) ℓ + 9 d_i d_j/(2π) + (d_i² + d_j²)/2 (PHYSICS.md). For rods of
    unequal length ℓ² becomes ℓ_i ℓ_j and (d_i + d_j) ℓ becomes (d_i + d_j)(ℓ_i + ℓ_j)/2 (the combination the
    orientation average of a Minkowski sum gives; with equal lengths this is exactly PHYSICS.md's formula).

    Parameters
    ----------
    length_i, length_j : float
        Tip-to-tip lengths ℓ, m.
    diameter_i, diameter_j : float
        Diameters d, m.
    """
    li, lj, di, dj = (float(v) for v in (length_i, length_j, diameter_i, diameter_j))
    for name, v in (("length_i", li), ("length_j", lj), ("diameter_i", di), ("diameter_j", dj)):
        _check(math.isfinite(v) and v > 0, name, f"must be a finite number > 0, got {v!r}")
    return (math.pi * li * lj / 8 + (3 + math.pi) / 4 * (di + dj) * (li + lj) / 2
            + 9 * di * dj / (2 * math.pi) + (di**2 + dj**2) / 2)


def mean_free_path(volume: float, counts: Sequence[float], lengths: Sequence[float],
                   diameters: Sequence[float]) -> np.ndarray:
    """Mean free path of each component of a homogeneous, randomly oriented rod gas.

    λ_i = V / √2 · 1 / Σ_j N_j σ_ij (PHYSICS.md), σ_ij from `cross_section`.

    Parameters
    ----------
    volume : float
        Container volume V, m³.
    counts : (K,) sequence of float
        Number of rods N_j of each component (all rods, tracked or not).
    lengths, diameters : (K,) sequence of float
        ℓ_j and d_j, m.

    Returns
    -------
    (K,) float ndarray
        λ_i, m.

    Examples
    --------
    >>> lam = mean_free_path(0.112 * 0.08 * 0.08, [192, 192], [0.01, 0.01], [0.75e-3, 1.35e-3])
    >>> [round(float(x) * 1e3, 2) for x in lam]
    [19.15, 16.57]
    """
    v = float(volume)
    _check(math.isfinite(v) and v > 0, "volume", f"must be a finite number > 0, got {volume!r}")
    k = len(counts)
    _check(k >= 1 and len(lengths) == k and len(diameters) == k, "counts, lengths, diameters",
           f"must have equal length >= 1, got {len(counts)}, {len(lengths)}, {len(diameters)}")
    n = np.asarray(counts, dtype=np.float64)
    _check(bool(np.all(np.isfinite(n) & (n >= 0))) and n.sum() > 0, "counts", "must be >= 0 with a positive sum")
    sig = np.array([[cross_section(lengths[i], lengths[j], diameters[i], diameters[j]) for j in range(k)]
                    for i in range(k)])
    return v / math.sqrt(2) / (sig @ n)


def wall_free_path(box: Box, *, reach: float = 0.0) -> float:
    """Mean free path between wall collisions of a homogeneous, isotropic gas in the box, m.

    The wall flux of such a gas is n v̄/4 per unit area, so a particle meets the walls at the rate
    v̄ S/(4V): λ_w = 4V/S (Cauchy's mean chord; 2L/3 for a cube of side L). A rod touches a wall when its
    centre is within its reach of it, so the box is shrunk by `reach` on every side.

    Parameters
    ----------
    box : Box
    reach : float
        Mean distance from a rod's centre to its farthest point along a wall normal, m; for a randomly
        oriented rod (ℓ − d)/4 + d/2.
    """
    lx, ly, lz = (s - 2 * reach for s in box.size)
    _check(min(lx, ly, lz) > 0, "reach", f"must be less than half the smallest box side, got {reach!r}")
    vol = lx * ly * lz
    area = 2 * (lx * ly + ly * lz + lx * lz)
    return 4 * vol / area


def rod_reach(rod: RodType) -> float:
    """Mean reach of a randomly oriented rod along a fixed direction, (ℓ − d)/4 + d/2, m."""
    return (rod.length - rod.diameter) / 4 + rod.diameter / 2


def collision_frequencies(t: np.ndarray, events: np.ndarray, present: np.ndarray, speed: np.ndarray, *,
                          free_path: float, t_min: float = T_MIN, t_max: float | None = None,
                          bin_width: float = 0.5) -> dict[str, np.ndarray]:
    """Measured collision frequency per particle in time bins, against the kinetic theory v̄/λ.

    Parameters
    ----------
    t : (F,) float ndarray
        Time of each frame, s (consecutive frames).
    events : (P, F) float ndarray
        Events per particle and frame interval.
    present : (P, F) bool ndarray
        Particle seen in the frame.
    speed : (P, F) float ndarray
        |v| of each particle, m/s (NaN where not seen).
    free_path : float
        λ, m.
    t_min, t_max : float
        Window, s.
    bin_width : float
        Bin width, s.

    Returns
    -------
    dict of (K,) float ndarray
        ``t`` (bin centre, s), ``nu`` (events / particle-time, 1/s), ``nu_err`` (Poisson), ``nu_theory``
        (v̄/λ, v̄ the mean speed of the particle-frames of the bin), ``ratio`` (nu/nu_theory).
    """
    t = np.asarray(t, dtype=np.float64)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else float("nan")
    hi = float(t.max()) if t_max is None else float(t_max)
    empty = {k: np.zeros(0) for k in ("t", "nu", "nu_err", "nu_theory", "ratio")}
    if not (math.isfinite(dt) and hi > t_min):
        return empty
    nb = max(1, int(math.floor((hi - t_min) / bin_width + 1e-9)))
    edges = t_min + bin_width * np.arange(nb + 1)
    ev = np.where(present, events, 0.0).sum(axis=0)
    nseen = present.sum(axis=0).astype(np.float64)
    sp_ok = np.isfinite(speed) & present
    sp_sum = np.where(sp_ok, speed, 0.0).sum(axis=0)
    sp_n = sp_ok.sum(axis=0)
    b = np.searchsorted(edges, t, side="left") - 1  # frame k belongs to bin with edges[b] < t_k ≤ edges[b+1]
    inb = (t > t_min) & (b >= 0) & (b < nb)
    m = np.bincount(b[inb], weights=ev[inb], minlength=nb)
    expo = np.bincount(b[inb], weights=nseen[inb] * dt, minlength=nb)
    ssum = np.bincount(b[inb], weights=sp_sum[inb], minlength=nb)
    scnt = np.bincount(b[inb], weights=sp_n[inb], minlength=nb)
    ok = (expo > 0) & (scnt > 0)
    nu = m[ok] / expo[ok]
    vbar = ssum[ok] / scnt[ok]
    theory = vbar / free_path
    return {"t": 0.5 * (edges[:-1] + edges[1:])[ok], "nu": nu, "nu_err": np.sqrt(m[ok]) / expo[ok],
            "nu_theory": theory, "ratio": nu / theory}


# --------------------------------------------------------------------------------------------------------
# the whole analysis
# --------------------------------------------------------------------------------------------------------
@dataclass
class Analysis:
    """Everything `analyze` measured on one drop; `to_dict` gives the JSON form the report is drawn from.

    Attributes
    ----------
    source : str
        ``"fit"`` (measured) or ``"truth"``.
    experiment : Experiment
    components : list of ComponentEnergies
    haff : dict
        (rodtype, kind) → HaffFit for kind in `FIT_KINDS`.
    collisions : dict
        (rodtype, "particle" | "wall") → (cumulative (F,), CollisionFit, frequencies dict).
    free_paths : dict
        ``"particle"`` → (K,) λ_i per rod type, ``"wall"`` → (K,) λ_w per rod type, m.
    ratios : dict
        kind → per-frame (ratio, err) of component 1 over component 2 and the summary (mean over the
        window, bootstrap error).
    params : dict
        t_min, t_max, n_boot, seed, file, and what was left out.
    notes : list of str
        Remarks for the reader (particles without a rod type, energy cross-checks …).
    """

    source: str
    experiment: Experiment
    components: list[ComponentEnergies]
    haff: dict[tuple[int, str], HaffFit]
    collisions: dict[tuple[int, str], tuple[np.ndarray, CollisionFit, dict[str, np.ndarray]]]
    free_paths: dict[str, np.ndarray]
    ratios: dict[str, dict[str, Any]]
    params: dict[str, Any]
    notes: list[str] = field(default_factory=list)

    def component(self, rodtype: int) -> ComponentEnergies:
        """The component of rod type `rodtype` (1-based)."""
        for c in self.components:
            if c.rodtype == rodtype:
                return c
        raise KeyError(f"analysis: no particles of rod type {rodtype}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary with the per-frame series the figures need (NaN → None)."""
        comps = []
        for c in self.components:
            cd: dict[str, Any] = {
                "rodtype": c.rodtype, "name": c.name, "n_particles": int(len(c.particles)),
                "count": c.count("total").tolist(), "mean": {}, "sem": {},
                "mean_speed": c.mean_speed().tolist(),
                "haff": {k: self.haff[(c.rodtype, k)].as_dict() for k in FIT_KINDS if (c.rodtype, k) in self.haff},
                "collisions": {},
                "partition": _partition(c, self.params["t_min"], self.params.get("t_max")),
            }
            for kind in _KINDS:
                cd["mean"][kind] = c.mean(kind).tolist()
                cd["sem"][kind] = c.sem(kind).tolist()
            for kind in ("particle", "wall"):
                if (c.rodtype, kind) in self.collisions:
                    cum, fit, freq = self.collisions[(c.rodtype, kind)]
                    cd["collisions"][kind] = {"cumulative": cum.tolist(), "fit": fit.as_dict(),
                                              "frequency": {k: v.tolist() for k, v in freq.items()}}
            comps.append(cd)
        frames = self.components[0].frames if self.components else np.zeros(0, int)
        t = self.components[0].t if self.components else np.zeros(0)
        d = {
            "source": self.source,
            "experiment": {"name": self.experiment.name, "n_rods": self.experiment.n_rods,
                           "rod_counts": self.experiment.rod_counts(), "fps": self.experiment.fps,
                           "cooling_start_frame": self.experiment.cooling_start_frame,
                           "box": list(self.experiment.box.size),
                           "rod_types": [asdict(r) for r in self.experiment.rod_types]},
            "params": self.params,
            "frames": frames.tolist(), "t": t.tolist(),
            "components": comps,
            "ratios": _jsonable(self.ratios),
            "free_paths": {k: v.tolist() for k, v in self.free_paths.items()},
            "notes": list(self.notes),
        }
        return _jsonable(d)


def _partition(c: ComponentEnergies, t_min: float, t_max: float | None) -> dict[str, float]:
    """Mean energy per DOF over the cooling window (mean of the per-frame means), J."""
    sel = _window(c.t, t_min, t_max)
    out = {}
    for kind in DOF_KINDS + PARTICLE_KINDS:
        m = c.mean(kind)[sel]
        m = m[np.isfinite(m)]
        out[kind] = float(m.mean()) if len(m) else float("nan")
    return out


def _jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, float | np.floating):
        return float(o) if math.isfinite(o) else None
    return o


def _ratio_summary(a: ComponentEnergies, b: ComponentEnergies, kind: str, t_min: float, t_max: float | None,
                   wa: np.ndarray | None, wb: np.ndarray | None) -> dict[str, Any]:
    r, err = energy_ratio(a, b, kind)
    sel = _window(a.t, t_min, t_max) & np.isfinite(r)
    mean = float(np.mean(r[sel])) if sel.any() else float("nan")
    boot = float("nan")
    if wa is not None and wb is not None and sel.any():
        ma, _ = _resampled_means(a.values[kind][:, sel], wa)
        mb, _ = _resampled_means(b.values[kind][:, sel], wb)
        with np.errstate(invalid="ignore", divide="ignore"):
            rb = ma / mb
        ok = np.all(np.isfinite(rb), axis=1)
        if ok.sum() > 1:
            boot = float(np.std(rb[ok].mean(axis=1), ddof=1))
    return {"ratio": r, "err": err, "mean": mean, "mean_err": boot, "n_frames": int(sel.sum())}


def analyze(experiment: Experiment, states: Table, events: Table | None, *, source: str,
            spin_known: bool, t_min: float = T_MIN, t_max: float | None = None, n_boot: int = 200,
            seed: int = 0, bin_width: float = 0.5) -> Analysis:
    """Analyse per-particle states and collision events of one drop.

    Parameters
    ----------
    experiment : Experiment
        Rod types (mass, J), counts, box, fps and cooling start.
    states : Table
        One row per particle and frame: frame, particle, rodtype (1-based), velocity (N, 3) m/s,
        omega (N, 3) rad/s (world), axis (N, 3).
    events : Table or None
        Collision events: frame (float), particle, kind (0 particle, 1 wall); None: no collision statistics.
    source : str
        ``"fit"`` or ``"truth"`` (recorded).
    spin_known : bool
        Whether omega includes the spin about the long axis.
    t_min, t_max : float
        Fit window, s.
    n_boot : int
        Bootstrap replicates over particles.
    seed : int
        Seed of the bootstrap.
    bin_width : float
        Bin width of the collision frequencies, s.

    Returns
    -------
    Analysis
    """
    _check(isinstance(n_boot, int) and n_boot >= 0, "n_boot", f"must be an integer >= 0, got {n_boot!r}")
    _check(math.isfinite(t_min), "t_min", f"must be finite, got {t_min!r}")
    _check(t_max is None or t_max > t_min, "t_max", f"must be greater than t_min ({t_min}), got {t_max!r}")
    _check(bin_width > 0, "bin_width", f"must be > 0, got {bin_width!r}")
    for col in ("frame", "particle", "rodtype", "velocity", "omega", "axis"):
        _check(col in states, "states", f"lacks column '{col}'")
    notes: list[str] = []
    ok = np.all(np.isfinite(states["velocity"]), axis=1) & (states["rodtype"] >= 1)
    ok &= states["rodtype"] <= len(experiment.rod_types)
    n_bad = int((~ok).sum())
    if n_bad:
        notes.append(f"{n_bad} of {len(states)} rows without a finite velocity or a known rod type were left out")
    s = states.select(ok)
    _check(len(s) > 0, "states", "no rows with a finite velocity and a known rod type")
    omega = np.where(np.isfinite(s["omega"]), s["omega"], np.nan)
    en = particle_energies(s["velocity"], omega, s["axis"], s["rodtype"], experiment.rod_types,
                           spin_known=spin_known)
    frames = np.arange(int(s["frame"].min()), int(s["frame"].max()) + 1)
    comps = component_energies(s["frame"], s["particle"], s["rodtype"], en, np.linalg.norm(s["velocity"], axis=1),
                               experiment=experiment, frames=frames)
    rng = np.random.default_rng(seed)
    weights = {c.rodtype: (_bootstrap_weights(len(c.particles), n_boot, rng) if n_boot and len(c.particles) > 1
                           else None) for c in comps}
    haff: dict[tuple[int, str], HaffFit] = {}
    for c in comps:
        for kind in FIT_KINDS:
            w = weights[c.rodtype]
            haff[(c.rodtype, kind)] = fit_haff_particles(c.t, c.values[kind], t_min=t_min, t_max=t_max,
                                                         n_boot=n_boot if w is not None else 0, weights=w)
            if not haff[(c.rodtype, kind)].ok:
                notes.append(f"Haff fit of {c.name} {kind}: {haff[(c.rodtype, kind)].message}")
    ratios: dict[str, dict[str, Any]] = {}
    if len(comps) >= 2:
        a, b = comps[0], comps[1]
        for kind in FIT_KINDS:
            ratios[kind] = _ratio_summary(a, b, kind, t_min, t_max, weights[a.rodtype], weights[b.rodtype])
            ratios[kind]["numerator"], ratios[kind]["denominator"] = a.rodtype, b.rodtype
    counts = experiment.rod_counts()
    lam_p = mean_free_path(experiment.box.volume, counts, [r.length for r in experiment.rod_types],
                           [r.diameter for r in experiment.rod_types]) if sum(counts) else \
        np.full(len(experiment.rod_types), np.nan)
    lam_w = np.array([wall_free_path(experiment.box, reach=rod_reach(r)) for r in experiment.rod_types])
    collisions: dict[tuple[int, str], tuple[np.ndarray, CollisionFit, dict[str, np.ndarray]]] = {}
    if events is not None:
        for col in ("frame", "particle", "kind"):
            _check(col in events, "events", f"lacks column '{col}'")
        for c in comps:
            row_of = {int(p): i for i, p in enumerate(c.particles)}
            rows = np.array([row_of.get(int(p), -1) for p in events["particle"]], dtype=np.int64)
            present = np.isfinite(c.values["trans"])
            tau = haff[(c.rodtype, "total")].tau
            for kind, code in (("particle", 0), ("wall", 1)):
                r = np.where(events["kind"] == code, rows, -1)
                ev = events_per_frame(events["frame"], r, c.frames, len(c.particles))
                cum, fit = fit_collisions(c.t, ev, present, tau=tau, t_min=t_min, t_max=t_max,
                                          n_boot=n_boot if weights[c.rodtype] is not None else 0,
                                          weights=weights[c.rodtype])
                lam = lam_p[c.rodtype - 1] if kind == "particle" else lam_w[c.rodtype - 1]
                freq = collision_frequencies(c.t, ev, present, c.speed, free_path=float(lam), t_min=t_min,
                                             t_max=t_max, bin_width=bin_width)
                collisions[(c.rodtype, kind)] = (cum, fit, freq)
    else:
        notes.append("no collision events: collision statistics left out")
    params = {"t_min": float(t_min), "t_max": t_max, "n_boot": int(n_boot), "seed": int(seed),
              "bin_width": float(bin_width), "spin_known": bool(spin_known)}
    return Analysis(source, experiment, comps, haff, collisions, {"particle": lam_p, "wall": lam_w}, ratios,
                    params, notes)


# --------------------------------------------------------------------------------------------------------
# from an experiment file
# --------------------------------------------------------------------------------------------------------
def _mode_per_particle(particle: np.ndarray, value: np.ndarray) -> dict[int, int]:
    """The most frequent value of each particle (ties: the smaller value)."""
    if len(particle) == 0:
        return {}
    pairs, cnt = np.unique(np.column_stack([particle, value]), axis=0, return_counts=True)
    order = np.lexsort((pairs[:, 1], -cnt, pairs[:, 0]))
    pairs = pairs[order]
    first = np.ones(len(pairs), bool)
    first[1:] = pairs[1:, 0] != pairs[:-1, 0]
    return {int(p): int(v) for p, v in pairs[first]}


def measured_rodtypes(path, experiment: Experiment, particles: np.ndarray, *, rods: Table | None = None
                      ) -> dict[int, int]:
    """Rod type of each track: the most frequent known ``rodtype`` of its ``/rods`` rows, else the type of
    its colour (palette or composition, when the colour holds one type only).

    Parameters
    ----------
    rods : Table, optional
        ``/rods`` (particle, rodtype, color) already read from `path`.

    Returns
    -------
    dict
        particle → 1-based rod type (particles without one are absent).
    """
    from tracker import store

    out: dict[int, int] = {}
    if rods is None:
        if not store.has_group(path, "rods"):
            return out
        rods = store.read_table(path, "rods", columns=["particle", "rodtype", "color"])
    sel = rods["particle"] >= 0
    known = sel & (rods["rodtype"] >= 1) & (rods["rodtype"] <= len(experiment.rod_types))
    out.update(_mode_per_particle(rods["particle"][known], rods["rodtype"][known]))
    colors = _mode_per_particle(rods["particle"][sel], rods["color"][sel])
    for p, col in colors.items():
        if p in out or not 0 <= col < len(experiment.palette):
            continue
        rt = experiment.palette[col].rodtype
        if rt is None:
            types = experiment.types_of_color(col)
            rt = types[0] if len(types) == 1 else None
        if rt is not None:
            out[p] = rt
    wanted = set(np.unique(particles).tolist())
    return {p: r for p, r in out.items() if p in wanted}


def _measured_rows(rods: Table | None, ids: np.ndarray, n_fit: np.ndarray) -> np.ndarray:
    """Rows of each track (sorted `ids`) that were measured: its `rods` rows (``/rods``) with 3D endpoints;
    the fitted rows `n_fit` where the file has no ``/rods`` (`rods` None). Fitted rows alone also count the
    frames interpolated across gaps, which would let a ghost seen in a few frames far apart pass as a long
    track.
    """
    if rods is None:
        return n_fit
    seen = rods["particle"][(rods["particle"] >= 0) & np.all(np.isfinite(rods["p1"]), axis=1)]
    pid, cnt = np.unique(seen, return_counts=True)
    out = np.zeros(len(ids), dtype=np.int64)
    if len(pid):
        pos = np.clip(np.searchsorted(pid, ids), 0, len(pid) - 1)
        hit = pid[pos] == ids
        out[hit] = cnt[pos[hit]]
    return out


def analyze_file(path, *, truth: bool = False, t_min: float = T_MIN, t_max: float | None = None,
                 n_boot: int = 200, seed: int = 0, tracked_only: bool = False, bin_width: float = 0.5,
                 merge_frames: float = 2.0, min_track_time: float = MIN_TRACK_TIME) -> Analysis:
    """Analyse one experiment file: measured data (``/fit``, ``/collisions``) or, with `truth`, the
    simulator's ``/truth/states`` and ``/truth/collisions``.

    Parameters
    ----------
    path : path-like
        Experiment file.
    truth : bool
        Analyse the truth tables instead of the measured ones.
    t_min, t_max : float
        Haff fit window, s.
    n_boot : int
        Bootstrap replicates over particles (0: covariance errors only).
    seed : int
        Bootstrap seed.
    tracked_only : bool
        Truth only: keep the rods of tracked colours (what the cameras could see), not every rod.
    bin_width : float
        Collision-frequency bins, s.
    merge_frames : float
        Truth only: contacts of one particle with one partner closer than this many frames count once.
    min_track_time : float
        Measured data only: tracks seen for this long or less (s; their ``/rods`` rows with 3D endpoints /
        fps, or their fitted rows when there is no ``/rods``) are left out, with a note. Such short tracks are
        mostly ghosts (a wrong stereo pair followed for a few frames) whose straight fits can be fast: on the
        full simulated drop's detected rods 19 tracks of at most 10 rows, 0.12 % of the rows, held a quarter of
        the late cooling's kinetic energy and doubled the thick rods' Haff time (docs/analysis.md); fitted
        across their gaps, ghosts seen in 3–6 frames ran to 11–25 fitted rows. 0: keep every track.

    Raises
    ------
    StoreError
        Missing file or table.
    AnalysisError
        Tables the analysis cannot use.
    """
    from tracker import store
    from tracker.evaluate import truth_events

    exp = store.read_experiment(path)
    if truth:
        if not store.has_group(path, "truth/states"):
            raise store.StoreError(f"{path}: has no /truth/states (run `rodtrack simulate` to make one)")
        st = store.read_table(path, "truth/states")
        if tracked_only:
            st = st.select(np.isin(st["color"], exp.palette.tracked))
        events = None
        if store.has_group(path, "truth/collisions"):
            tc = store.read_table(path, "truth/collisions")
            events = truth_events(tc, fps=exp.fps, particles=np.unique(st["particle"]), merge_frames=merge_frames)
        ana = analyze(exp, st, events, source="truth", spin_known=True, t_min=t_min, t_max=t_max, n_boot=n_boot,
                      seed=seed, bin_width=bin_width)
        if store.has_group(path, "truth/energy"):
            ana.notes.extend(_check_truth_energy(store.read_table(path, "truth/energy"), ana, tracked_only))
    else:
        if not store.has_group(path, "fit"):
            raise store.StoreError(f"{path}: has no /fit (run `rodtrack fit` first, or use --truth)")
        fit = store.read_table(path, "fit")
        _check(isinstance(min_track_time, int | float) and math.isfinite(min_track_time) and min_track_time >= 0,
               "min_track_time", "must be a finite number >= 0")
        rods = store.read_table(path, "rods", columns=["particle", "rodtype", "color", "p1"]) \
            if store.has_group(path, "rods") else None
        ids, n_rows = np.unique(fit["particle"], return_counts=True)
        n_seen = _measured_rows(rods, ids, n_rows)
        short = ids[n_seen / exp.fps <= min_track_time] if min_track_time > 0 else ids[:0]
        if len(short):
            gone = np.isin(fit["particle"], short)
            fit = fit.select(~gone)
        types = measured_rodtypes(path, exp, fit["particle"], rods=rods)
        rt = np.array([types.get(int(p), 0) for p in fit["particle"]], dtype=np.int16)
        cols = dict(fit.columns)
        cols["rodtype"] = rt
        st = Table(cols)
        events = store.read_table(path, "collisions") if store.has_group(path, "collisions") else None
        ana = analyze(exp, st, events, source="fit", spin_known=False, t_min=t_min, t_max=t_max, n_boot=n_boot,
                      seed=seed, bin_width=bin_width)
        if fit.attrs.get("noise_factor_applied") is True:
            used = fit.attrs.get("noise_scale_used")
            centre = (f"; the centres' calibrated in the residuals' tails: × {' / '.join(f'{x:.2f}' for x in used)}"
                      " (x / y / z)" if fit.attrs.get("tail_rounds", 0) and used is not None else "")
            ana.notes.append(f"the fit took the measurement errors as persisting over frames: noise level × "
                             f"{fit.attrs['length_noise_scale']:.2f}, the factor measured on the rod lengths"
                             f"{centre} (`rodtrack fit --white-noise` takes them as white)")
        if len(short):
            ana.notes.append(f"{len(short)} tracks seen for {min_track_time:g} s or less ({int(gone.sum())} rows) were "
                             "left out (min_track_time)")
        n_untyped = len(set(fit["particle"].tolist()) - set(types))
        if n_untyped:
            ana.notes.append(f"{n_untyped} tracks without a rod type (neither /rods nor the colour tells it) "
                             "were left out")
    ana.params.update({"file": str(path), "tracked_only": bool(tracked_only),
                       "min_track_time": float(min_track_time) if not truth else 0.0})
    return ana


def _check_truth_energy(energy: Table, ana: Analysis, tracked_only: bool) -> list[str]:
    """Compare the simulator's per-frame energy totals with the ones computed here from the states."""
    if tracked_only:
        return []
    worst = 0.0
    for c in ana.components:
        sel = energy["rodtype"] == c.rodtype
        fr = energy["frame"][sel]
        col = np.searchsorted(c.frames, fr)
        ok = (col < len(c.frames))
        ok[ok] &= c.frames[col[ok]] == fr[ok]
        for key, kind, scale in (("e_x", "x", 1.0), ("e_y", "y", 1.0), ("e_z", "z", 1.0),
                                 ("e_rot_perp", "rot_perp", 2.0), ("e_rot_par", "rot_par", 1.0)):
            mine = np.where(np.isfinite(c.values[kind]), c.values[kind], 0.0).sum(axis=0)[col[ok]] * scale
            theirs = energy[key][sel][ok]
            denom = np.maximum(np.abs(theirs), 1e-300)
            rel = np.abs(mine - theirs) / denom
            big = np.abs(theirs) > 1e-6 * np.nanmax(np.abs(theirs)) if len(theirs) else np.zeros(0, bool)
            if big.any():
                worst = max(worst, float(rel[big].max()))
    if worst > 1e-6:
        return [f"/truth/energy differs from the energies computed from /truth/states by up to {worst:.2%}"]
    return [f"/truth/energy agrees with the energies computed from /truth/states (max deviation {worst:.1e})"]
