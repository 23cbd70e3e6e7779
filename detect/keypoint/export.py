"""Export of the keypoint network to TorchScript and ONNX.

Both exports hold the inference network (batch norm and the input normalisation folded into the
convolutions, `detect.keypoint.model.fuse_batchnorm`): input ``image`` (N, 3, H, W) float32, BGR 0–255, H
and W multiples of 32; output ``maps`` (N, 2C + 7G, H/4, W/4), the raw maps of `detect.keypoint.model`
(decode them with `detect.keypoint.decode.decode_maps`, or as described there). N, H and W are dynamic.
The classes and map layout travel with the file: inside the TorchScript archive as ``rodtrack.json``, next
to the ONNX file as ``<file>.json``.

TorchScript uses `torch.jit.trace` (deprecated by torch in favour of `torch.export`, but still the format
that C++ and older runtimes load; the deprecation warning is silenced here). ONNX uses torch's
TorchScript-based exporter (``dynamo=False``), which needs the ``onnx`` package (in ``rodtrack[keypoint]``).
"""

from __future__ import annotations

import contextlib
import json
import os
import warnings
from pathlib import Path
from typing import Any

import torch

from detect.keypoint.io import KeypointModel, load_model
from detect.keypoint.model import AXIS_SCALE, MULTIPLE, STRIDE, WIDTH_SCALE, fuse_batchnorm

__all__ = ["export_onnx", "export_torchscript", "load_torchscript", "metadata"]

METADATA_NAME = "rodtrack.json"


def metadata(model: KeypointModel) -> dict[str, Any]:
    """What a runtime needs besides the weights: classes, stride, scales and the channel layout."""
    c = len(model.classes)
    g = model.net.n_groups
    return {
        "format": "rodtrack-keypoint-export", "version": 1, "classes": list(model.classes), "stride": STRIDE,
        "multiple": MULTIPLE, "axis_scale": AXIS_SCALE, "width_scale": WIDTH_SCALE,
        "input": "image: (N, 3, H, W) float32, BGR 0-255, H and W multiples of 32",
        "groups": list(model.net.groups),
        "channels": {"centre": [0, c], "endpoint": [c, 2 * c],
                     "regression": [2 * c, 2 * c + 7 * g],
                     "regression_layout": "per group g: offset x, y; axis cos, sin; width; end offset x, y"},
        "training": {k: model.training.get(k) for k in ("command", "heldout") if k in model.training},
    }


def _example(shape: tuple[int, int, int]) -> torch.Tensor:
    n, h, w = shape
    if h % MULTIPLE or w % MULTIPLE or n < 1:
        raise ValueError(f"example_shape: (N, H, W) with N >= 1 and H, W multiples of {MULTIPLE}, got {shape}")
    g = torch.Generator().manual_seed(0)
    return torch.rand((n, 3, h, w), generator=g) * 255.0


@contextlib.contextmanager
def _quiet_jit():
    """torch.jit's tracing, saving and loading announce their deprecation; the archives work as they are."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning, message=r".*torch\.jit.*")
        yield


def _atomic(path: Path, write) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def export_torchscript(model: str | os.PathLike | KeypointModel | None, path: str | os.PathLike, *,
                       example_shape: tuple[int, int, int] = (1, 256, 320)) -> Path:
    """Write the inference network as a frozen TorchScript archive.

    Parameters
    ----------
    model : path-like, KeypointModel or None
        The model (None: the shipped one).
    path : path-like
        Output file (written atomically).
    example_shape : (N, H, W)
        Size of the tracing input (the archive accepts any N and multiples of 32).

    Returns
    -------
    Path
    """
    km = load_model(model)
    net = fuse_batchnorm(km.net)
    x = _example(example_shape)
    meta = json.dumps(metadata(km))
    with torch.no_grad(), _quiet_jit():
        traced = torch.jit.freeze(torch.jit.trace(net, x))

    def write(tmp: Path) -> None:
        with _quiet_jit():
            torch.jit.save(traced, str(tmp), _extra_files={METADATA_NAME: meta})

    return _atomic(Path(path), write)


def load_torchscript(path: str | os.PathLike) -> tuple[torch.jit.ScriptModule, dict[str, Any]]:
    """Read an archive of `export_torchscript`: the module and its metadata."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: TorchScript file not found")
    extra = {METADATA_NAME: ""}
    with _quiet_jit():
        try:
            module = torch.jit.load(str(p), map_location="cpu", _extra_files=extra)
        except RuntimeError as e:
            raise ValueError(f"{p}: not a TorchScript archive ({e})") from None
    try:
        meta = json.loads(extra[METADATA_NAME])
    except json.JSONDecodeError:
        raise ValueError(f"{p}: no rodtrack metadata in the archive") from None
    return module, meta


def export_onnx(model: str | os.PathLike | KeypointModel | None, path: str | os.PathLike, *,
                example_shape: tuple[int, int, int] = (1, 256, 320), opset: int = 17) -> Path:
    """Write the inference network as ONNX (dynamic N, H, W) and its metadata as ``<path>.json``.

    Parameters
    ----------
    model : path-like, KeypointModel or None
        The model (None: the shipped one).
    path : path-like
        Output file (written atomically).
    example_shape : (N, H, W)
        Size of the tracing input.
    opset : int
        ONNX opset.

    Raises
    ------
    ImportError
        The ``onnx`` package (needed by torch's exporter) is missing.
    """
    try:
        import onnx  # noqa: F401
    except ImportError:
        raise ImportError("ONNX export needs the onnx package: pip install 'rodtrack[keypoint]'",
                          name="onnx") from None
    km = load_model(model)
    net = fuse_batchnorm(km.net)
    x = _example(example_shape)
    p = Path(path)

    def write(tmp: Path) -> None:
        with torch.no_grad(), warnings.catch_warnings():
            # the TorchScript-based exporter announces its deprecation; it is the one that needs no onnxscript
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("ignore", FutureWarning)
            torch.onnx.export(net, (x,), str(tmp), input_names=["image"], output_names=["maps"],
                              dynamic_axes={"image": {0: "batch", 2: "height", 3: "width"},
                                            "maps": {0: "batch", 2: "height4", 3: "width4"}},
                              opset_version=int(opset), dynamo=False)

    _atomic(p, write)
    side = p.with_name(p.name + ".json")
    _atomic(side, lambda tmp: tmp.write_text(json.dumps(metadata(km), indent=1)))
    return p
