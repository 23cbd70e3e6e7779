"""tracker.analysis: energies per DOF, Haff fits (accuracy and calibrated errors), collisions, free paths.

`make_truth_drop` builds a small hand-made /truth file whose physics is known exactly (the DEM is not
needed): each velocity / angular-velocity component is √(2E/m)·x(t) with x a unit Ornstein–Uhlenbeck
process (a particle's energy is correlated from frame to frame, as in a gas), E per DOF following Haff's law
after the start of cooling; collisions are Poisson events with rate C/(τ + t). The report and evaluate
tests import it from here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tracker import store
from tracker.analysis import (
    AnalysisError,
    analyze,
    analyze_file,
    collision_frequencies,
    cross_section,
    energy_ratio,
    events_per_frame,
    fit_collisions,
    fit_haff,
    fit_haff_particles,
    haff_energy,
    mean_free_path,
    particle_energies,
    wall_free_path,
)
from tracker.config import Box, mixture
from tracker.evaluate import truth_endpoints
from tracker.store import Table

E0, TAU = 1e-7, 1.5


# --------------------------------------------------------------------------------------------------------
# a hand-made truth drop
# --------------------------------------------------------------------------------------------------------
def _ou(rng, shape, n_frames, phi):
    x = np.empty(shape + (n_frames,))
    x[..., 0] = rng.standard_normal(shape)
    z = rng.standard_normal(shape + (n_frames,)) * math.sqrt(1 - phi**2)
    for k in range(1, n_frames):
        x[..., k] = phi * x[..., k - 1] + z[..., k]
    return x


def _quat_from_z(u):
    """Unit quaternions (w, x, y, z) turning body z onto the unit vectors u (N, 3)."""
    z = np.array([0.0, 0.0, 1.0])
    c = u @ z
    axis = np.cross(np.broadcast_to(z, u.shape), u)
    s = np.linalg.norm(axis, axis=1)
    half = np.arctan2(s, c) / 2
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.where(s[:, None] > 1e-12, axis / s[:, None], np.array([1.0, 0.0, 0.0]))
    return np.column_stack([np.cos(half), n * np.sin(half)[:, None]])


def make_truth_drop(path, *, n_rods=48, seed=0, tau=TAU, e0=E0, cooling_frames=300, heating_frames=20,
                    corr_time=0.2, rot_ratio=0.6, spin_ratio=0.3, c_particle=4.0, c_wall=1.5, energy_table=True):
    """Write a hand-made simulated drop (``/config``, ``/truth/states``, ``/truth/collisions``,
    ``/truth/energy``) and return (experiment, truth parameters).

    E per translational DOF = e0/(1 + t/τ)² for t ≥ 0 (e0 while heating), the same for both rod types; each
    rotational DOF about a short axis carries rot_ratio of it, the spin spin_ratio. Per-particle collision
    rates C/(τ + t) (particle) and C_w/(τ + t) (wall) for t > 0.
    """
    rng = np.random.default_rng(seed)
    exp = mixture().with_counts(n_rods).replace(cooling_start_frame=heating_frames, name="hand-made")
    rodtype, color = (np.array(v) for v in exp.particle_table())
    n_frames = heating_frames + cooling_frames
    frames = np.arange(n_frames)
    t = exp.frame_time(frames)
    e_dof = np.where(t >= 0, haff_energy(np.maximum(t, 0), e0, tau), e0)
    phi = math.exp(-1 / exp.fps / corr_time)
    mass = np.array([r.mass for r in exp.rod_types])[rodtype - 1]
    jp = np.array([r.J_perp for r in exp.rod_types])[rodtype - 1]
    ja = np.array([r.J_par for r in exp.rod_types])[rodtype - 1]
    xv = _ou(rng, (n_rods, 3), n_frames, phi)
    xw = _ou(rng, (n_rods, 3), n_frames, phi)
    vel = np.sqrt(2 * e_dof[None, None, :] / mass[:, None, None]) * xv  # (P, 3, F)
    u = rng.standard_normal((n_rods, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    e1 = np.cross(u, rng.standard_normal((n_rods, 3)))
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(u, e1)
    amp_p = np.sqrt(2 * rot_ratio * e_dof[None, :] / jp[:, None])
    amp_a = np.sqrt(2 * spin_ratio * e_dof[None, :] / ja[:, None])
    omega = (e1[:, :, None] * (amp_p * xw[:, 0])[:, None] + e2[:, :, None] * (amp_p * xw[:, 1])[:, None]
             + u[:, :, None] * (amp_a * xw[:, 2])[:, None])
    half = np.array(exp.box.half)
    c0 = rng.uniform(-0.8, 0.8, (n_rods, 3)) * (half - 6e-3)
    pos = c0[:, :, None] + np.cumsum(vel, axis=2) / exp.fps
    lo, span = -(half - 6e-3), 2 * (half - 6e-3)
    q = np.mod(pos - lo[None, :, None], 2 * span[None, :, None])
    pos = lo[None, :, None] + np.where(q > span[None, :, None], 2 * span[None, :, None] - q, q)
    quat = _quat_from_z(u)
    rows = {
        "frame": np.repeat(frames, n_rods), "particle": np.tile(np.arange(n_rods), n_frames),
        "rodtype": np.tile(rodtype, n_frames), "color": np.tile(color, n_frames),
        "center": pos.transpose(2, 0, 1).reshape(-1, 3), "axis": np.tile(u, (n_frames, 1)),
        "quat": np.tile(quat, (n_frames, 1)), "velocity": vel.transpose(2, 0, 1).reshape(-1, 3),
        "omega": omega.transpose(2, 0, 1).reshape(-1, 3),
    }
    states = Table(rows)
    # collisions: Poisson with rate C/(τ + t) per particle for t > 0 (constant C/τ while heating)
    times, ii, jj = [], [], []
    dt = 1 / exp.fps
    for k in range(1, n_frames):
        ta, tb = t[k - 1], t[k]
        dg = (math.log1p(max(tb, 0) / tau) - math.log1p(max(ta, 0) / tau)) + (min(tb, 0) - min(ta, 0)) / tau
        npair = rng.poisson(n_rods * c_particle * dg / 2)
        for _ in range(npair):
            i, j = rng.choice(n_rods, 2, replace=False)
            times.append((k - 1 + rng.uniform()) * dt)
            ii.append(i)
            jj.append(j)
        nw = rng.poisson(n_rods * c_wall * dg)
        for _ in range(nw):
            times.append((k - 1 + rng.uniform()) * dt)
            ii.append(rng.integers(n_rods))
            jj.append(-int(rng.integers(1, 7)))
    coll = Table({"time": np.array(times), "i": np.array(ii), "j": np.array(jj)})
    tables = {"truth/states": states, "truth/collisions": coll}
    if energy_table:
        en = particle_energies(states["velocity"], states["omega"], states["axis"], states["rodtype"],
                               exp.rod_types, spin_known=True)
        fr, rt, cols = [], [], {k: [] for k in ("e_x", "e_y", "e_z", "e_rot_perp", "e_rot_par")}
        for f in frames:
            for r in (1, 2):
                sel = (states["frame"] == f) & (states["rodtype"] == r)
                fr.append(f)
                rt.append(r)
                cols["e_x"].append(en["x"][sel].sum())
                cols["e_y"].append(en["y"][sel].sum())
                cols["e_z"].append(en["z"][sel].sum())
                cols["e_rot_perp"].append(en["rot"][sel].sum())
                cols["e_rot_par"].append(en["rot_par"][sel].sum())
        tables["truth/energy"] = Table({"frame": fr, "rodtype": rt, **cols})
    store.create(path, exp, tables=tables)
    return exp, {"e0": e0, "tau": tau, "c_particle": c_particle, "c_wall": c_wall, "rot_ratio": rot_ratio,
                 "spin_ratio": spin_ratio}


def measured_copy(path_truth, path_out, *, track_offset=100):
    """A perfect 'measured' file from a truth drop: /rods, /fit (ω⊥ only), /collisions; track id =
    truth id + offset, tracked colours only."""
    exp = store.read_experiment(path_truth)
    st = store.read_table(path_truth, "truth/states")
    st = st.select(np.isin(st["color"], exp.palette.tracked))
    lengths = np.array([r.length for r in exp.rod_types])
    p1, p2 = truth_endpoints(st, lengths)
    n = len(st)
    rods = Table({"frame": st["frame"], "particle": st["particle"] + track_offset, "color": st["color"],
                  "rodtype": st["rodtype"], "p1": p1, "p2": p2, "reproj_err": np.zeros(n),
                  "det": -np.ones((n, 2), int)})
    w = st["omega"]
    u = st["axis"]
    w_perp = w - np.sum(w * u, axis=1, keepdims=True) * u
    fit = Table({"frame": st["frame"], "particle": st["particle"] + track_offset, "center": st["center"],
                 "velocity": st["velocity"], "axis": u, "omega": w_perp})
    from tracker.evaluate import truth_events

    ev = truth_events(store.read_table(path_truth, "truth/collisions"), fps=exp.fps,
                      particles=np.unique(st["particle"]))
    coll = Table({"time": ev["time"], "frame": ev["frame"], "particle": ev["particle"] + track_offset,
                  "kind": ev["kind"], "partner": np.where(ev["partner"] >= 0, ev["partner"] + track_offset,
                                                         ev["partner"])})
    store.create(path_out, exp, tables={"rods": rods, "fit": fit, "collisions": coll})
    return exp


@pytest.fixture(scope="module")
def truth_drop(tmp_path_factory):
    path = tmp_path_factory.mktemp("drop") / "sim.h5"
    exp, params = make_truth_drop(path, n_rods=96, seed=3)
    return path, exp, params


# --------------------------------------------------------------------------------------------------------
# Haff's law
# --------------------------------------------------------------------------------------------------------
T = np.arange(-20, 700) / 100.0


def test_haff_fit_recovers_tau_and_e0_within_one_percent():
    rng = np.random.default_rng(7)
    e = haff_energy(T, E0, TAU) * (1 + 0.02 * rng.standard_normal(len(T)))
    f = fit_haff(T, e)
    assert f.ok
    assert abs(f.tau / TAU - 1) < 0.01
    assert abs(f.e0 / E0 - 1) < 0.01
    assert f.n_points == int(np.sum(T > 0.2))
    # the noise level was 2 % per frame: the dispersion says so
    assert f.dispersion == pytest.approx(0.02**2, rel=0.15)


def test_haff_fit_of_a_particle_ensemble_recovers_parameters():
    rng = np.random.default_rng(11)
    v = _ensemble(rng, n_particles=400)
    f = fit_haff_particles(T, v, n_boot=100, seed=1)
    # 400 particles whose energies stay correlated for 0.3 s: a few % of scatter, and the fit says so
    assert abs(f.tau - TAU) < 2 * f.tau_boot < 0.08 * TAU
    assert abs(f.e0 - E0) < 2 * f.e0_boot < 0.08 * E0


def test_haff_fit_equals_scipy_curve_fit_with_the_same_weights():
    from scipy.optimize import curve_fit

    rng = np.random.default_rng(2)
    n = rng.integers(20, 60, len(T)).astype(float)
    e = haff_energy(T, E0, TAU) * (1 + 0.3 / np.sqrt(n) * rng.standard_normal(len(T)))
    f = fit_haff(T, e, counts=n)
    sel = T > 0.2
    sigma = f(T[sel]) / np.sqrt(n[sel])  # the converged model weights
    p, cov = curve_fit(lambda t, e0, tau: haff_energy(t, e0, tau), T[sel], e[sel], p0=[1.2 * E0, 1.0],
                       sigma=sigma, absolute_sigma=False)
    assert f.e0 == pytest.approx(p[0], rel=1e-6)
    assert f.tau == pytest.approx(p[1], rel=1e-6)
    assert np.array(f.cov) == pytest.approx(cov, rel=1e-3)


def test_haff_covariance_errors_are_calibrated_for_independent_scatter():
    inside_tau = inside_e0 = 0
    n = 1500
    for s in range(n):
        rng = np.random.default_rng(1000 + s)
        e = haff_energy(T, E0, TAU) * (1 + 0.05 * rng.standard_normal(len(T)))
        f = fit_haff(T, e)
        inside_tau += abs(f.tau - TAU) <= f.tau_err
        inside_e0 += abs(f.e0 - E0) <= f.e0_err
    assert 0.60 <= inside_tau / n <= 0.75
    assert 0.60 <= inside_e0 / n <= 0.75


def _ensemble(rng, *, n_particles=60, corr_time=0.3):
    """(P, F) per-particle energies: Haff mean, each particle's energy correlated over ~corr_time."""
    phi = math.exp(-0.01 / corr_time)
    x = _ou(rng, (n_particles, 3), len(T), phi)
    return haff_energy(T, E0, TAU)[None, :] * np.mean(x**2, axis=1)


def test_haff_bootstrap_errors_are_calibrated_for_correlated_particles():
    inside = {"tau_boot": 0, "e0_boot": 0, "tau_err": 0, "e0_err": 0}
    n = 250
    for s in range(n):
        rng = np.random.default_rng(5000 + s)
        f = fit_haff_particles(T, _ensemble(rng), n_boot=100, seed=s)
        assert f.n_boot >= 95
        inside["tau_boot"] += abs(f.tau - TAU) <= f.tau_boot
        inside["e0_boot"] += abs(f.e0 - E0) <= f.e0_boot
        inside["tau_err"] += abs(f.tau - TAU) <= f.tau_err
        inside["e0_err"] += abs(f.e0 - E0) <= f.e0_err
    assert 0.60 <= inside["tau_boot"] / n <= 0.75
    assert 0.60 <= inside["e0_boot"] / n <= 0.75
    # the covariance error assumes independent frames: far too small here, which is why the bootstrap exists
    assert inside["tau_err"] / n < 0.35


def test_haff_fit_fails_clearly():
    f = fit_haff(T, haff_energy(T, E0, -30.0))  # energy grows
    assert not f.ok and "decay" in f.message and math.isnan(f.tau)
    f = fit_haff(np.array([0.0, 0.1, 0.3]), np.array([1.0, 0.9, 0.8]))
    assert not f.ok and "frames" in f.message
    with pytest.raises(AnalysisError, match="energy"):
        fit_haff(T, np.ones(3))


# --------------------------------------------------------------------------------------------------------
# mean free paths
# --------------------------------------------------------------------------------------------------------
def test_mean_free_path_against_a_hand_computation():
    # the mixture: V = 11.2 × 8 × 8 cm, 192 + 192 rods of ℓ = 10 mm, d = 0.75 and 1.35 mm
    ell, d1, d2 = 10e-3, 0.75e-3, 1.35e-3
    vol = 0.112 * 0.080 * 0.080
    # σ11 = π ℓ²/8 + (3+π)/4 · 2 d1 ℓ + 9 d1²/(2π) + d1²
    s11 = 3.9269908e-5 + 1.5353982 * 1.5e-3 * 1e-2 + 9 * 0.5625e-6 / (2 * math.pi) + 0.5625e-6
    s22 = 3.9269908e-5 + 1.5353982 * 2.7e-3 * 1e-2 + 9 * 1.8225e-6 / (2 * math.pi) + 1.8225e-6
    s12 = 3.9269908e-5 + 1.5353982 * 2.1e-3 * 1e-2 + 9 * 1.0125e-6 / (2 * math.pi) + (0.5625e-6 + 1.8225e-6) / 2
    assert cross_section(ell, ell, d1, d1) == pytest.approx(s11, rel=1e-7)
    assert cross_section(ell, ell, d1, d2) == pytest.approx(s12, rel=1e-7)
    lam1 = vol / math.sqrt(2) / (192 * s11 + 192 * s12)
    lam2 = vol / math.sqrt(2) / (192 * s12 + 192 * s22)
    lam = mean_free_path(vol, [192, 192], [ell, ell], [d1, d2])
    assert lam == pytest.approx([lam1, lam2], rel=1e-7)
    assert lam[0] * 1e3 == pytest.approx(19.15, abs=0.01)
    assert lam[1] * 1e3 == pytest.approx(16.57, abs=0.01)
    # doubling the number of rods halves the free path; a monodisperse gas is 1/(√2 n σ)
    assert mean_free_path(vol, [384, 384], [ell, ell], [d1, d2]) == pytest.approx(lam / 2)
    assert mean_free_path(vol, [100], [ell], [d1])[0] == pytest.approx(vol / (math.sqrt(2) * 100 * s11))


def test_mean_free_path_validates_its_input():
    with pytest.raises(AnalysisError, match="volume"):
        mean_free_path(-1.0, [1], [0.01], [0.001])
    with pytest.raises(AnalysisError, match="equal length"):
        mean_free_path(1.0, [1, 2], [0.01], [0.001])
    with pytest.raises(AnalysisError, match="diameter_i"):
        cross_section(0.01, 0.01, float("nan"), 0.001)


def test_wall_free_path_is_cauchys_mean_chord():
    assert wall_free_path(Box(0.1, 0.1, 0.1)) == pytest.approx(2 * 0.1 / 3)
    assert wall_free_path(Box(0.1, 0.1, 0.1), reach=0.01) == pytest.approx(2 * 0.08 / 3)


# --------------------------------------------------------------------------------------------------------
# energies
# --------------------------------------------------------------------------------------------------------
def _quat_rotate_inverse(q, v):
    """World → body: rotate v (N, 3) by the inverse of unit quaternions q (N, 4) w, x, y, z."""
    w, x, y, z = q.T
    r = np.empty((len(q), 3, 3))
    r[:, 0] = np.column_stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)])
    r[:, 1] = np.column_stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)])
    r[:, 2] = np.column_stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)])
    return np.einsum("nji,nj->ni", r, v)  # Rᵀ v


def test_energy_per_dof_from_truth_states_against_a_direct_computation(truth_drop):
    path, exp, _ = truth_drop
    st = store.read_table(path, "truth/states")
    ana = analyze_file(path, truth=True, n_boot=0)
    # direct: body-frame angular velocity from the quaternion, E = ½ ωᵀ J ω with J = diag(J⊥, J⊥, J∥)
    wb = _quat_rotate_inverse(st["quat"], st["omega"])
    for rt, rod in enumerate(exp.rod_types, start=1):
        comp = ana.component(rt)
        for f in comp.frames[::23]:
            sel = (st["frame"] == f) & (st["rodtype"] == rt)
            v, w = st["velocity"][sel], wb[sel]
            col = np.flatnonzero(comp.frames == f)[0]
            for dof, axis in (("x", 0), ("y", 1), ("z", 2)):
                assert comp.mean(dof)[col] == pytest.approx(np.mean(0.5 * rod.mass * v[:, axis] ** 2), rel=1e-10)
            rot_perp = np.mean(0.5 * rod.J_perp * (w[:, 0] ** 2 + w[:, 1] ** 2))
            rot_par = np.mean(0.5 * rod.J_par * w[:, 2] ** 2)
            assert comp.mean("rot_perp")[col] == pytest.approx(rot_perp / 2, rel=1e-8)  # per short axis
            assert comp.mean("rot_par")[col] == pytest.approx(rot_par, rel=1e-8)
            assert comp.mean("total")[col] == pytest.approx(comp.mean("trans")[col] + rot_perp, rel=1e-8)
            assert comp.mean("all")[col] == pytest.approx(comp.mean("total")[col] + rot_par, rel=1e-8)
    # the simulator's /truth/energy totals agree with these energies
    assert any("agrees" in n for n in ana.notes)


def test_energy_partition_follows_the_generated_ratios(truth_drop):
    path, _, p = truth_drop
    ana = analyze_file(path, truth=True, n_boot=0)
    for c in ana.components:
        part = ana.to_dict()["components"][c.rodtype - 1]["partition"]
        trans_dof = part["trans"] / 3
        assert part["rot_perp"] / trans_dof == pytest.approx(p["rot_ratio"], rel=0.15)
        assert part["rot_par"] / trans_dof == pytest.approx(p["spin_ratio"], rel=0.2)


def test_measured_energies_exclude_the_invisible_spin():
    rt = np.array([1, 2])
    v = np.array([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0]])
    u = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    w = np.array([[3.0, 0.0, 50.0], [7.0, 4.0, 0.0]])  # the first has spin 50 rad/s, the second 7 rad/s
    exp = mixture()
    m = particle_energies(v, w, u, rt, exp.rod_types, spin_known=False)
    t = particle_energies(v, w, u, rt, exp.rod_types, spin_known=True)
    assert np.all(np.isnan(m["rot_par"]))
    jp = [r.J_perp for r in exp.rod_types]
    assert m["rot"] == pytest.approx([0.5 * jp[0] * 9.0, 0.5 * jp[1] * 16.0])
    assert m["total"] == pytest.approx(t["total"])
    assert t["rot_par"] == pytest.approx([0.5 * exp.rod_types[0].J_par * 2500, 0.5 * exp.rod_types[1].J_par * 49])
    assert m["x"] == pytest.approx([0.5 * 22e-6 * 0.01, 0.0])


def test_energy_ratio_and_its_ensemble_error(truth_drop):
    path, _, _ = truth_drop
    ana = analyze_file(path, truth=True, n_boot=50)
    a, b = ana.components
    r, err = energy_ratio(a, b, "trans")
    col = 150
    ea, eb = a.values["trans"][:, col], b.values["trans"][:, col]
    direct = ea.mean() / eb.mean()
    sd = direct * math.hypot(ea.std(ddof=1) / math.sqrt(len(ea)) / ea.mean(),
                             eb.std(ddof=1) / math.sqrt(len(eb)) / eb.mean())
    assert r[col] == pytest.approx(direct)
    assert err[col] == pytest.approx(sd)
    # equal energy per DOF was generated for both types: E_T1/E_T2 ≈ 1 within its bootstrap error
    s = ana.ratios["trans"]
    assert abs(s["mean"] - 1) < 4 * s["mean_err"]
    assert s["mean_err"] > 0


def test_particle_twice_in_a_frame_is_refused():
    exp = mixture()
    st = Table({"frame": [0, 0], "particle": [1, 1], "rodtype": [1, 1], "velocity": np.ones((2, 3)),
                "omega": np.zeros((2, 3)), "axis": np.tile([0.0, 0.0, 1.0], (2, 1))})
    with pytest.raises(AnalysisError, match="more than once"):
        analyze(exp, st, None, source="fit", spin_known=False, n_boot=0)


# --------------------------------------------------------------------------------------------------------
# collisions
# --------------------------------------------------------------------------------------------------------
def test_collision_fit_recovers_the_prefactor():
    rng = np.random.default_rng(4)
    fps, tau, c_true, n_p = 100.0, 1.5, 5.0, 200
    frames = np.arange(-20, 700)
    t = frames / fps
    g = np.log1p(np.maximum(t, 0) / tau)
    dg = np.diff(g, prepend=g[0])
    ev = rng.poisson(c_true * dg[None, :] * np.ones((n_p, 1))).astype(float)
    present = np.ones_like(ev, bool)
    cum, fit = fit_collisions(t, ev, present, tau=tau, n_boot=200, seed=0)
    assert abs(fit.c - c_true) < 3 * fit.c_err
    assert fit.c_boot == pytest.approx(fit.c_err, rel=0.3)  # independent events: bootstrap ≈ Poisson
    assert abs(fit.tau_free - tau) < 3 * fit.tau_free_err
    assert cum[-1] == pytest.approx(ev[:, t > 0].sum() / n_p)
    assert fit.n_events == int(ev[:, t > 0.2].sum())
    # the model starts at t_min: N(t) − N(t_min) = C (ln(1 + t/τ) − ln(1 + t_min/τ))
    assert fit(np.array([0.2]))[0] == pytest.approx(0.0)


def test_events_are_binned_into_their_frame_interval():
    frames = np.arange(0, 5)
    ev = events_per_frame(np.array([0.5, 1.0, 1.01, 4.7, 9.0]), np.array([0, 0, 1, 1, 0]), frames, 2)
    # (0, 1] holds 0.5 and 1.0; (1, 2] holds 1.01; 4.7 falls after the last frame; 9.0 outside
    assert ev.tolist() == [[0, 2, 0, 0, 0], [0, 0, 1, 0, 0]]


def test_collision_frequency_matches_theory_when_the_gas_obeys_it():
    rng = np.random.default_rng(8)
    fps, lam, n_p = 100.0, 0.02, 300
    t = np.arange(0, 600) / fps
    speed = 0.1 / (1 + t / 1.5)
    sp = np.tile(speed, (n_p, 1))
    ev = rng.poisson(sp / lam / fps).astype(float)
    fq = collision_frequencies(t, ev, np.ones_like(ev, bool), sp, free_path=lam, bin_width=0.5)
    assert len(fq["t"]) == 11
    assert np.all(np.abs(fq["ratio"] - 1) < 4 * fq["nu_err"] / fq["nu_theory"])


def test_truth_analysis_recovers_the_generated_drop(truth_drop):
    path, exp, p = truth_drop
    ana = analyze_file(path, truth=True, n_boot=100, seed=1)
    for c in ana.components:
        f = ana.haff[(c.rodtype, "trans")]
        assert f.ok and f.n_boot >= 95
        assert abs(f.tau - p["tau"]) < 4 * f.tau_boot
        assert abs(f.e0 - 3 * p["e0"]) < 4 * f.e0_boot
        _, cf, freq = ana.collisions[(c.rodtype, "particle")]
        assert abs(cf.c - p["c_particle"]) < 4 * cf.c_boot
        _, wf, _ = ana.collisions[(c.rodtype, "wall")]
        assert abs(wf.c - p["c_wall"]) < 4 * wf.c_boot
        assert len(freq["t"]) == 5
    d = ana.to_dict()
    assert d["source"] == "truth" and len(d["t"]) == 320
    lam = mean_free_path(exp.box.volume, exp.rod_counts(), [r.length for r in exp.rod_types],
                         [r.diameter for r in exp.rod_types])
    assert d["free_paths"]["particle"] == pytest.approx(lam.tolist())


def test_tracked_only_keeps_the_coloured_rods(truth_drop):
    path, exp, _ = truth_drop
    ana = analyze_file(path, truth=True, tracked_only=True, n_boot=0)
    _, color = exp.particle_table()
    n_tracked = sum(1 for c in color if c in exp.palette.tracked)
    assert sum(len(c.particles) for c in ana.components) == n_tracked


def test_measured_analysis_takes_rod_types_from_rods_or_colour(tmp_path, truth_drop):
    path, exp, _ = truth_drop
    meas = tmp_path / "exp.h5"
    measured_copy(path, meas)
    ana = analyze_file(meas, n_boot=0)
    truth = analyze_file(path, truth=True, tracked_only=True, n_boot=0)
    assert ana.source == "fit" and not ana.params["spin_known"]
    for c in ana.components:
        tc = truth.component(c.rodtype)
        assert np.allclose(c.mean("total"), tc.mean("total"), equal_nan=True)
        assert np.all(np.isnan(c.mean("rot_par")))
        assert ana.haff[(c.rodtype, "total")].tau == pytest.approx(truth.haff[(c.rodtype, "total")].tau)
    # without a rodtype in /rods the colour tells it (each colour holds one type in the mixture preset)
    rods = store.read_table(meas, "rods")
    rods["rodtype"] = np.zeros(len(rods), np.int16)
    store.write_table(meas, "rods", rods)
    ana2 = analyze_file(meas, n_boot=0)
    assert [len(c.particles) for c in ana2.components] == [len(c.particles) for c in ana.components]


def _ghost_drop(tmp_path, truth_drop, n_fit, every=1):
    """The measured copy of the truth drop with a ghost track (particle 9999, a thick rod's colour) crossing the
    cooling at 0.25 m/s: `n_fit` /fit rows from frame 500 on, and a /rods row on every `every`-th of them.
    Returns (the file, the truth's Haff τ of the thick rods' total energy, the thick type)."""
    path, exp, _ = truth_drop
    meas = tmp_path / "exp.h5"
    measured_copy(path, meas)
    truth = analyze_file(path, truth=True, tracked_only=True, n_boot=0)
    fit = store.read_table(meas, "fit")
    rods = store.read_table(meas, "rods")
    fr = np.arange(500, 500 + n_fit)
    ghost = {"frame": fr, "particle": np.full(n_fit, 9999), "center": np.outer(fr - 500, [0.0025, 0.0, 0.0]),
             "velocity": np.tile([0.25, 0.0, 0.0], (n_fit, 1)), "axis": np.tile([0.0, 0.0, 1.0], (n_fit, 1)),
             "omega": np.zeros((n_fit, 3))}
    fit = Table({k: np.concatenate([fit[k], np.asarray(v, dtype=fit[k].dtype)]) for k, v in ghost.items()})
    thick = [i + 1 for i, r in enumerate(exp.rod_types) if r.name == "thick"][0]
    seen, c = fr[::every], ghost["center"][::every]
    n = len(seen)
    row = {"frame": seen, "particle": np.full(n, 9999), "color": np.full(n, rods["color"][rods["rodtype"] == thick][0]),
           "rodtype": np.full(n, thick), "p1": c, "p2": c + [0.0, 0.0, 0.01], "reproj_err": np.zeros(n),
           "det": -np.ones((n, 2), int)}
    rods = Table({k: np.concatenate([rods[k], np.asarray(v, dtype=rods[k].dtype)]) for k, v in row.items()})
    store.write_table(meas, "fit", fit, force=True)
    store.write_table(meas, "rods", rods, force=True)
    return meas, truth.haff[(thick, "total")].tau, thick


def test_short_ghost_tracks_are_left_out(tmp_path, truth_drop):
    """A ghost (a wrong stereo pair followed for 10 frames, 0.1 s) crossing the cooling at 0.25 m/s: with it the
    thick rods' Haff time is off by a factor, left out (`min_track_time` 0.1 s, the default) it is the truth's
    again, and the note says so; `min_track_time` 0 keeps it."""
    meas, tau_true, thick = _ghost_drop(tmp_path, truth_drop, 10)
    kept = analyze_file(meas, n_boot=0, min_track_time=0.0)
    assert abs(kept.haff[(thick, "total")].tau / tau_true - 1) > 0.3
    ana = analyze_file(meas, n_boot=0)
    assert ana.haff[(thick, "total")].tau == pytest.approx(tau_true)
    assert any("1 tracks seen for 0.1 s or less (10 rows)" in n for n in ana.notes)
    assert ana.params["min_track_time"] == 0.1
    with pytest.raises(AnalysisError, match="min_track_time"):
        analyze_file(meas, n_boot=0, min_track_time=-1.0)


def test_a_ghost_fitted_across_gaps_counts_its_measured_rows(tmp_path, truth_drop):
    """A ghost seen in 5 frames spread over 20 (its fit bridges the gaps between them: 20 /fit rows, 0.2 s) is
    left out all the same: `min_track_time` counts the /rods rows with 3D endpoints, not the fitted rows."""
    meas, tau_true, thick = _ghost_drop(tmp_path, truth_drop, 20, every=4)
    ana = analyze_file(meas, n_boot=0)
    assert ana.haff[(thick, "total")].tau == pytest.approx(tau_true)
    assert any("1 tracks seen for 0.1 s or less (20 rows)" in n for n in ana.notes)
    kept = analyze_file(meas, n_boot=0, min_track_time=0.0)
    assert abs(kept.haff[(thick, "total")].tau / tau_true - 1) > 0.3


def test_missing_tables_are_named(tmp_path):
    p = tmp_path / "empty.h5"
    store.create(p, mixture())
    with pytest.raises(store.StoreError, match="no /fit"):
        analyze_file(p)
    with pytest.raises(store.StoreError, match="no /truth/states"):
        analyze_file(p, truth=True)
