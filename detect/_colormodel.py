"""Pixel colour models of the colour detector: Gaussian mixtures in CIELAB and the look-up table they give.

A palette colour is modelled by a Gaussian mixture over the CIELAB values (L 0–100, a and b about ±100, D65)
of its pixels, and so is the background (the back wall, shadows, glare, the box). The classifier labels a
colour with the class of highest prior-weighted likelihood; a colour that is far from every rod class
(Mahalanobis distance above `max_mahalanobis` to the nearest component) is background whatever the
likelihoods say. The decision is tabulated once over colours quantised to `bits` per channel (a LUT), and
re-tabulated for a frame whose exposure or white balance differs (per-channel gains that map the frame's
wall colour onto the model's).

A palette without learned models (only ``rgb`` per colour, DESIGN.md) gets one Gaussian per colour around
its reference colour and a two-component background around the measured wall colour; `detect.palette_learn`
fits the mixtures from frames with known rods and stores them in the palette JSON (docs/detection.md).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from tracker.config import BACKGROUND_RGB, ConfigError, Palette

#: Default spread (standard deviation in CIELAB units: L, a, b) of a colour class without a learned model.
HAND_SIGMA = (10.0, 7.0, 7.0)
#: Default background model without a learned one: (mean offset from the wall in L, standard deviations).
HAND_BACKGROUND = (((0.0, 0.0, 0.0), (6.0, 3.0, 3.0), 0.7), ((-10.0, 0.0, 0.0), (8.0, 3.0, 3.0), 0.3))
#: Key of the learned model in a colour's (and the palette's background) extra fields.
MODEL_KEY = "lab_gmm"


def bgr_to_lab(bgr: np.ndarray) -> np.ndarray:
    """CIELAB of sRGB colours.

    Parameters
    ----------
    bgr : (..., 3) array_like
        B, G, R in 0–255 (floats allowed, clipped to 0–255).

    Returns
    -------
    (..., 3) float64 ndarray
        L (0–100), a, b.
    """
    a = np.clip(np.asarray(bgr, dtype=np.float32), 0, 255) / np.float32(255.0)
    shape = a.shape
    lab = cv2.cvtColor(np.ascontiguousarray(a.reshape(-1, 1, 3)), cv2.COLOR_BGR2Lab)
    return lab.reshape(shape).astype(np.float64)


def rgb_to_lab(rgb: Sequence[float]) -> np.ndarray:
    """CIELAB (3,) of one sRGB colour given as R, G, B in 0–255."""
    r, g, b = rgb
    return bgr_to_lab(np.array([b, g, r], dtype=np.float64))


@dataclass(frozen=True)
class Gaussians:
    """A Gaussian mixture in CIELAB.

    Parameters
    ----------
    means : (k, 3) float ndarray
    covs : (k, 3, 3) float ndarray
        Symmetric positive definite.
    weights : (k,) float ndarray
        Sum to 1.
    """

    means: np.ndarray
    covs: np.ndarray
    weights: np.ndarray

    def __post_init__(self) -> None:
        m = np.asarray(self.means, dtype=np.float64).reshape(-1, 3)
        c = np.asarray(self.covs, dtype=np.float64).reshape(-1, 3, 3)
        w = np.asarray(self.weights, dtype=np.float64).reshape(-1)
        if not (len(m) == len(c) == len(w) >= 1):
            raise ValueError("colour model: means, covariances and weights must have the same length >= 1")
        if not (np.all(np.isfinite(m)) and np.all(np.isfinite(c)) and np.all(np.isfinite(w))):
            raise ValueError("colour model: means, covariances and weights must be finite")
        if np.any(w < 0) or w.sum() <= 0:
            raise ValueError("colour model: weights must be >= 0 with a positive sum")
        c = 0.5 * (c + np.transpose(c, (0, 2, 1)))
        try:
            np.linalg.cholesky(c)
        except np.linalg.LinAlgError:
            raise ValueError("colour model: every covariance must be positive definite") from None
        object.__setattr__(self, "means", m)
        object.__setattr__(self, "covs", c)
        object.__setattr__(self, "weights", w / w.sum())

    def __len__(self) -> int:
        return len(self.weights)

    def component_terms(self, lab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per component: log(weight · density) and squared Mahalanobis distance.

        Parameters
        ----------
        lab : (N, 3) float ndarray

        Returns
        -------
        logp, d2 : (N, k) float ndarray
        """
        n = len(lab)
        logp = np.empty((n, len(self)))
        d2 = np.empty((n, len(self)))
        for j in range(len(self)):
            chol = np.linalg.cholesky(self.covs[j])
            z = np.linalg.solve(chol, (lab - self.means[j]).T)
            d2[:, j] = np.sum(z * z, axis=0)
            logdet = 2.0 * np.sum(np.log(np.diag(chol)))
            logp[:, j] = np.log(max(self.weights[j], 1e-300)) - 0.5 * (d2[:, j] + logdet + 3 * np.log(2 * np.pi))
        return logp, d2

    def loglik(self, lab: np.ndarray) -> np.ndarray:
        """Log density of the mixture at (N, 3) CIELAB points, (N,)."""
        logp, _ = self.component_terms(lab)
        return _logsumexp(logp)

    def to_dict(self) -> dict[str, Any]:
        """JSON form: ``{"means": [[L, a, b], …], "covariances": [[[…]]], "weights": […]}``."""
        return {
            "means": np.round(self.means, 4).tolist(),
            "covariances": np.round(self.covs, 4).tolist(),
            "weights": np.round(self.weights, 6).tolist(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str) -> Gaussians:
        """Read the JSON form; errors name `where`."""
        try:
            return cls(np.asarray(data["means"], dtype=np.float64), np.asarray(data["covariances"], dtype=np.float64),
                       np.asarray(data["weights"], dtype=np.float64))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: invalid {MODEL_KEY} ({exc})") from None

    @classmethod
    def single(cls, mean: Sequence[float], sigma: Sequence[float]) -> Gaussians:
        """One Gaussian with a diagonal covariance."""
        return cls(np.asarray([mean], dtype=np.float64), np.diag(np.square(np.asarray(sigma, float)))[None],
                   np.ones(1))


def _logsumexp(a: np.ndarray) -> np.ndarray:
    m = np.max(a, axis=1)
    return m + np.log(np.sum(np.exp(a - m[:, None]), axis=1))


@dataclass(frozen=True)
class ColorModel:
    """The pixel classifier of one palette.

    Parameters
    ----------
    classes : tuple of Gaussians
        One per palette colour, in palette order.
    background : Gaussians
        Everything that is not a rod.
    log_prior : (ncolors + 1,) float ndarray
        Log prior of each colour class and, last, of the background.
    wall_bgr : (3,) float ndarray
        The wall colour (B, G, R 0–255) at the exposure the models describe.
    max_mahalanobis : float
        A colour farther than this (in standard deviations) from every component of every colour class is
        background.
    """

    classes: tuple[Gaussians, ...]
    background: Gaussians
    log_prior: np.ndarray
    wall_bgr: np.ndarray
    max_mahalanobis: float = 4.5

    @classmethod
    def from_palette(cls, palette: Palette, *, max_mahalanobis: float | None = None) -> ColorModel:
        """The learned models stored in `palette` (``lab_gmm`` fields), or defaults around the rgb values.

        Raises
        ------
        ConfigError
            A stored model is malformed.
        """
        classes = []
        learned = []
        for c in palette.colors:
            if MODEL_KEY in c.extra:
                classes.append(Gaussians.from_dict(c.extra[MODEL_KEY], f"palette: colour '{c.name}'"))
                learned.append(True)
            else:
                classes.append(Gaussians.single(rgb_to_lab(c.rgb), HAND_SIGMA))
                learned.append(False)
        bg_extra = palette.extra.get("background", {})
        if not isinstance(bg_extra, Mapping):
            raise ConfigError("palette: background must be a JSON object")
        wall_rgb = bg_extra.get("wall_rgb", BACKGROUND_RGB)
        try:
            wall = np.asarray(wall_rgb, dtype=np.float64)[::-1].copy()
        except (TypeError, ValueError):
            raise ConfigError(f"palette: background.wall_rgb must be 3 numbers, got {wall_rgb!r}") from None
        if wall.shape != (3,) or not np.all((wall > 0) & (wall <= 255)):
            raise ConfigError(f"palette: background.wall_rgb must be 3 numbers in (0, 255], got {wall_rgb!r}")
        if MODEL_KEY in bg_extra:
            background = Gaussians.from_dict(bg_extra[MODEL_KEY], "palette: background")
        else:
            wl = bgr_to_lab(wall)
            means = [wl + np.asarray(off) for off, _, _ in HAND_BACKGROUND]
            covs = [np.diag(np.square(s)) for _, s, _ in HAND_BACKGROUND]
            background = Gaussians(np.array(means), np.array(covs), np.array([w for _, _, w in HAND_BACKGROUND]))
        priors = bg_extra.get("priors")
        if priors is not None:
            try:
                p = np.asarray(priors, dtype=np.float64)
            except (TypeError, ValueError):
                raise ConfigError("palette: background.priors must be numbers") from None
            if p.shape != (len(palette) + 1,) or not np.all(np.isfinite(p) & (p > 0)):
                raise ConfigError(f"palette: background.priors must be {len(palette) + 1} positive numbers")
        else:
            p = np.r_[np.full(len(palette), 0.15 / len(palette)), 0.85]
        mm = max_mahalanobis if max_mahalanobis is not None else bg_extra.get("max_mahalanobis", 4.5)
        try:
            mm = float(mm)
        except (TypeError, ValueError):
            raise ConfigError(f"palette: background.max_mahalanobis must be a number, got {mm!r}") from None
        if not (np.isfinite(mm) and mm > 0):
            raise ConfigError(f"palette: max_mahalanobis must be > 0, got {mm!r}")
        return cls(tuple(classes), background, np.log(p / p.sum()), wall, float(mm))

    def classify_lab(self, lab: np.ndarray) -> np.ndarray:
        """Labels (N,) uint8 of CIELAB colours (N, 3): 0 background, 1 + palette index otherwise."""
        n = len(lab)
        scores = np.empty((n, len(self.classes) + 1))
        nearest = np.full(n, np.inf)
        for k, g in enumerate(self.classes):
            logp, d2 = g.component_terms(lab)
            scores[:, k] = _logsumexp(logp) + self.log_prior[k]
            nearest = np.minimum(nearest, d2.min(axis=1))
        scores[:, -1] = self.background.loglik(lab) + self.log_prior[-1]
        best = np.argmax(scores, axis=1)
        lbl = np.where(best == len(self.classes), 0, best + 1)
        lbl[nearest > self.max_mahalanobis ** 2] = 0
        return lbl.astype(np.uint8)

    def lut(self, gains: Sequence[float] = (1.0, 1.0, 1.0), *, bits: int = 5) -> np.ndarray:
        """The look-up table over quantised BGR colours, for a frame whose colours are the model's times
        ``1 / gains`` (B, G, R): a pixel's colour is multiplied by `gains` before it is classified.

        Returns
        -------
        (2 ** (3 bits),) uint8 ndarray
            Index ``b << 2 bits | g << bits | r`` of the colour quantised to `bits` per channel.
        """
        q = 1 << bits
        v = (np.arange(q) + 0.5) * (256.0 / q)
        b, g, r = np.meshgrid(v, v, v, indexing="ij")
        bgr = np.stack([b, g, r], axis=-1).reshape(-1, 3) * np.asarray(gains, dtype=np.float64)
        return self.classify_lab(bgr_to_lab(bgr))
