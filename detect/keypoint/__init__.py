"""The torch keypoint rod detector, trained on rendered frames (docs/keypoint.md).

A compact fully convolutional network predicts, per colour class (black rods are a class of their own), a
rod-centre heatmap, an order-free regression of the half-vector from the centre to the ends, the width and
heatmaps of the visible ends; decoding finds the peaks, refines them to sub-pixel positions and snaps the
ends to the visible ends. The output is the table of `detect.color.detect_rods`.

torch is optional: importing this package needs no torch, the functions below import it when called and
say in one line how to install it when it is missing. Submodules: `model` (the network), `decode`, `data`
(training samples), `train`, `infer`, `export`, `io` (model files) — those import torch.

Examples
--------
>>> from detect.keypoint import detect_rods_keypoint            # doctest: +SKIP
>>> rods = detect_rods_keypoint(image, palette=experiment.palette)   # doctest: +SKIP
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

    from tracker.config import Experiment, Palette
    from tracker.store import Table

__all__ = [
    "INSTALL_HINT",
    "SHIPPED_MODEL",
    "detect_frames_keypoint",
    "detect_rods_keypoint",
    "export_onnx",
    "export_torchscript",
    "load_model",
    "require_torch",
    "torch_available",
    "train_detector",
]

#: The one-line message when torch is missing.
INSTALL_HINT = "the keypoint detector needs torch: pip install 'rodtrack[keypoint]'"
#: The model shipped in the package (docs/keypoint.md has the command that reproduces it).
SHIPPED_MODEL = Path(__file__).with_name("model_v1.pt")


def torch_available() -> bool:
    """Whether torch can be imported."""
    try:
        importlib.import_module("torch")
    except ImportError:
        return False
    return True


def require_torch() -> None:
    """Import torch, or raise ImportError with `INSTALL_HINT` (one line)."""
    if not torch_available():
        raise ImportError(INSTALL_HINT, name="torch")


def _impl(module: str, name: str) -> Callable[..., Any]:
    require_torch()
    return getattr(importlib.import_module(f"detect.keypoint.{module}"), name)


# The wrappers below have the signatures of the implementations (tests/detect/test_keypoint_lazy.py checks
# that they agree), so that `help()` and editors show the real options without importing torch.
def detect_rods_keypoint(image: np.ndarray, *, palette: Palette, model: str | os.PathLike | Any | None = None,
                         device: str | Any | None = None, threshold: float = 0.3, end_threshold: float = 0.2,
                         snap_radius: float = 12.0, refine: bool = True, color_check: bool = True,
                         expected: int | None = None, include_untracked: bool = False) -> Table:
    """Detect the rods of one BGR frame with the keypoint model; see `detect.keypoint.infer`.

    Returns a `tracker.store.Table` with the columns of `detect.color.detect_rods`: color, x1, y1, x2, y2,
    width, score.
    """
    return _impl("infer", "detect_rods_keypoint")(
        image, palette=palette, model=model, device=device, threshold=threshold, end_threshold=end_threshold,
        snap_radius=snap_radius, refine=refine, color_check=color_check, expected=expected,
        include_untracked=include_untracked)


def detect_frames_keypoint(images: Iterable[np.ndarray], *, palette: Palette,
                           model: str | os.PathLike | Any | None = None, device: str | Any | None = None,
                           batch_size: int = 4, threshold: float = 0.3, end_threshold: float = 0.2,
                           snap_radius: float = 12.0, refine: bool = True, color_check: bool = True,
                           expected: int | None = None, include_untracked: bool = False) -> list[Table]:
    """Detect the rods of many frames in batches (device auto: cuda when available); see
    `detect.keypoint.infer.detect_frames_keypoint`. Returns one table per frame.
    """
    return _impl("infer", "detect_frames_keypoint")(
        images, palette=palette, model=model, device=device, batch_size=batch_size, threshold=threshold,
        end_threshold=end_threshold, snap_radius=snap_radius, refine=refine, color_check=color_check,
        expected=expected, include_untracked=include_untracked)


def load_model(path: str | os.PathLike | Any | None = None) -> Any:
    """Read a keypoint model file (default: the shipped model); see `detect.keypoint.io.load_model`."""
    return _impl("io", "load_model")(path)


def train_detector(out: str | os.PathLike, *, experiment: Experiment | None = None, frames: int = 200,
                   epochs: int = 10, seed: int = 0, real: Sequence[Any] = (), real_share: float = 0.5,
                   init: str | os.PathLike | Any | None = None, resume: bool = False,
                   cache: str | os.PathLike | None = None, workers: int = 1, lr: float | None = None,
                   batch: int = 16, crop: int = 160, crops_per_frame: int = 8, threads: int | None = None,
                   loader_workers: int = 1, device: str | None = None,
                   evaluate: Callable[[Any], Mapping[str, Any]] | None = None,
                   command: str | None = None, labels: str | None = None, quiet: bool = False) -> Any:
    """Render frames, train (or fine-tune on hand-corrected real frames) and write a model file; see
    `detect.keypoint.train.train_detector`.
    """
    return _impl("train", "train_detector")(
        out, experiment=experiment, frames=frames, epochs=epochs, seed=seed, real=real, real_share=real_share,
        init=init, resume=resume, cache=cache, workers=workers, lr=lr, batch=batch, crop=crop,
        crops_per_frame=crops_per_frame, threads=threads, loader_workers=loader_workers, device=device,
        evaluate=evaluate,
        command=command, labels=labels, quiet=quiet)


def export_torchscript(model: str | os.PathLike | Any | None, path: str | os.PathLike, *,
                       example_shape: tuple[int, int, int] = (1, 256, 320)) -> Path:
    """Write the inference network as frozen TorchScript; see `detect.keypoint.export`."""
    return _impl("export", "export_torchscript")(model, path, example_shape=example_shape)


def export_onnx(model: str | os.PathLike | Any | None, path: str | os.PathLike, *,
                example_shape: tuple[int, int, int] = (1, 256, 320), opset: int = 17) -> Path:
    """Write the inference network as ONNX (needs the onnx package); see `detect.keypoint.export`."""
    return _impl("export", "export_onnx")(model, path, example_shape=example_shape, opset=opset)
