"""Frames of one camera: a folder of numbered images or a video file, decoded in a background thread.

A folder holds images (png, jpg, jpeg, bmp, tif, tiff) whose names end in their frame number
(``000123.png``, ``cam1_0500.jpg``); a video (mp4, avi, mov, mkv) is numbered from 0. Images are decoded by
`decode_image` (simplejpeg for plain JPEG files, OpenCV for the rest: the same BGR uint8 pixels), videos by
OpenCV. `prefetch` overlaps decoding with detection: a thread reads ahead into a small queue (both decoders
release the GIL, so decoding and the numba detector run at the same time).

Examples
--------
>>> src = FrameSource("synth/cam1")                     # doctest: +SKIP
>>> for frame, image in prefetch(src):                  # doctest: +SKIP
...     ...
"""

from __future__ import annotations

import os
import queue
import re
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

__all__ = ["FrameError", "FrameSource", "IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "ImageHeader", "check_image",
           "decode_image", "image_header", "numbered_images", "prefetch", "read_image"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv")
_NUMBER = re.compile(r"(\d+)(?!.*\d)")


def check_image(image: Any, where: str = "image") -> np.ndarray:
    """A detector's input image checked: (H, W, 3) uint8 BGR, at least 8 × 8 px; returned C-contiguous.

    Raises
    ------
    TypeError
        `image` is not a numpy array.
    ValueError
        Wrong shape, dtype or size; the message starts with `where`.
    """
    if not isinstance(image, np.ndarray):
        raise TypeError(f"{where}: must be a numpy array, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{where}: must have shape (H, W, 3) (BGR), got {image.shape}")
    if image.dtype != np.uint8:
        raise ValueError(f"{where}: must be uint8, got {image.dtype}")
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise ValueError(f"{where}: must be at least 8 x 8 pixels, got {image.shape[1]} x {image.shape[0]}")
    return np.ascontiguousarray(image)


def numbered_images(folder: Path, *, skip_unnumbered: bool = False) -> dict[int, Path]:
    """The images of a folder by frame number (the last integer in the file name), in frame order.

    Parameters
    ----------
    folder : Path
        An existing folder (callers report a missing one in their own words).
    skip_unnumbered : bool
        Leave out images without a number instead of refusing them.

    Raises
    ------
    FrameError
        An image without a number (unless skipped), two images of one frame, or no numbered image.
    """
    files: dict[int, Path] = {}
    for f in sorted(folder.iterdir()):
        if f.suffix.lower() not in IMAGE_SUFFIXES or not f.is_file():
            continue
        m = _NUMBER.search(f.stem)
        if m is None:
            if skip_unnumbered:
                continue
            raise FrameError(f"{f}: image name has no frame number")
        n = int(m.group(1))
        if n in files:
            raise FrameError(f"{folder}: frame {n} appears twice ({files[n].name}, {f.name})")
        files[n] = f
    if not files:
        raise FrameError(f"{folder}: no numbered images ({', '.join(IMAGE_SUFFIXES)})")
    return dict(sorted(files.items()))


class FrameError(ValueError):
    """Frames that cannot be read: a missing or empty folder, an unreadable image or video, unnumbered or
    doubly numbered files. The message names the path.
    """


def read_image(path: str | os.PathLike) -> np.ndarray:
    """One image as (H, W, 3) uint8 BGR.

    Raises
    ------
    FrameError
        Missing file, not an image OpenCV can decode, a greyscale JPEG or PNG (OpenCV would give it three
        equal channels, in which no colour is found), or smaller than 8 x 8 px.
    """
    p = Path(path)
    if not p.is_file():
        raise FrameError(f"{p}: image not found")
    data = np.fromfile(p, dtype=np.uint8)
    header = _header_of(data[:_HEADER_MAX])
    if isinstance(header, ImageHeader) and header.channels < 3:
        raise _grey(p, header.channels)
    img = decode_image(data)
    if img is None:
        raise FrameError(f"{p}: not an image OpenCV can decode (corrupt or of another format)")
    if img.shape[0] < 8 or img.shape[1] < 8:
        raise FrameError(f"{p}: {img.shape[1]} x {img.shape[0]} px, too small for a camera frame (8 x 8 at least)")
    return img


def decode_image(data: np.ndarray | bytes) -> np.ndarray | None:
    """An encoded image (the bytes of a file) as (H, W, 3) uint8 BGR, or None when it cannot be decoded.

    The same pixels as ``cv2.imdecode(data, cv2.IMREAD_COLOR)``. A baseline or progressive JPEG without Exif
    data is decoded by simplejpeg (its own libjpeg-turbo build; bit-identical, and faster than OpenCV's on
    the project machine: 5.5 against 8.0 ms a 1280 × 960 frame between detections, 5-7 against 12-17 ms in
    a loop of decodes alone); anything else,
    a JPEG whose Exif orientation OpenCV applies, or a JPEG simplejpeg refuses (OpenCV decodes what it
    can of a truncated file), goes to OpenCV.
    """
    import cv2

    buf = np.frombuffer(data, np.uint8) if isinstance(data, bytes | bytearray | memoryview) else data
    if buf.size == 0:
        return None
    if _plain_jpeg(buf):
        try:
            import simplejpeg
        except ImportError:  # pragma: no cover - a dependency; a broken install falls back to OpenCV
            simplejpeg = None
        if simplejpeg is not None:
            try:
                return simplejpeg.decode_jpeg(buf, colorspace="BGR")
            except (ValueError, RuntimeError):
                pass
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


#: JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic): they carry the image size.
_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})


def _jpeg_segments(buf) -> Iterator[tuple[int, int]]:
    """(marker, offset) of a JPEG's header segments in `buf` (bytes or a uint8 array), from the one after the
    start of image: fill bytes skipped, up to the start of scan (yielded last), a byte that is no marker,
    or the end of `buf` (the marker and its length must lie in it).
    """
    i, n = 2, len(buf)
    while i + 4 <= n:
        if buf[i] != 0xFF:
            return
        marker = int(buf[i + 1])
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        yield marker, i
        if marker == 0xDA:  # start of scan: the header is over
            return
        i += 2 + ((int(buf[i + 2]) << 8) | int(buf[i + 3]))


class ImageHeader(NamedTuple):
    """What a JPEG's or PNG's header says of its image."""

    width: int
    height: int
    #: colour channels coded in the file: 1 for greyscale (2 for greyscale with alpha), 3 or 4 for colour (a
    #: PNG with a palette counts as 3)
    channels: int


#: How far into a file its JPEG frame header is looked for (an Exif thumbnail may come before it).
_HEADER_MAX = 256 * 1024
#: `_header_of`: the JPEG's frame header may lie beyond the bytes given.
_MORE = "more"


def _header_of(head: bytes | np.ndarray) -> ImageHeader | None | str:
    """The header of a JPEG or PNG whose first bytes are `head` (bytes, or a uint8 array: read in place); None
    when it is of neither format or the header does not say; `_MORE` when the JPEG's frame header may lie
    beyond `head`.
    """
    if bytes(head[:8]) == b"\x89PNG\r\n\x1a\n" and bytes(head[12:16]) == b"IHDR" and len(head) >= 26:
        channels = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}.get(int(head[25]), 3)
        return ImageHeader(int.from_bytes(bytes(head[16:20]), "big"), int.from_bytes(bytes(head[20:24]), "big"),
                           channels)
    if bytes(head[:2]) != b"\xff\xd8":
        return None
    for marker, i in _jpeg_segments(head):
        if marker in _SOF and i + 10 <= len(head):
            return ImageHeader(int.from_bytes(bytes(head[i + 7:i + 9]), "big"),
                               int.from_bytes(bytes(head[i + 5:i + 7]), "big"), int(head[i + 9]))
        if marker == 0xDA:
            return None
    return _MORE


def image_header(path: str | os.PathLike) -> ImageHeader | None:
    """Width, height and colour channels of a JPEG or PNG file from its header, without decoding it; None for
    other formats, or when the header does not say (a JPEG whose frame header lies beyond its first 256 kB).
    """
    with open(path, "rb") as fh:
        head = fh.read(4096)
        while True:
            header = _header_of(head)
            if header != _MORE:
                return header
            # the segments before the frame header run past what was read (an Exif thumbnail)
            more = fh.read(min(len(head), _HEADER_MAX - len(head)))
            if not more:
                return None
            head += more


def _grey(path: Path, channels: int) -> FrameError:
    return FrameError(f"{path}: a greyscale image ({channels} channel{'s' if channels > 1 else ''}); rods are "
                      "told apart by their colour, so the frames must be colour images")


def _plain_jpeg(buf: np.ndarray) -> bool:
    """Whether `buf` starts as a JPEG whose header segments (up to the first scan) hold no Exif block."""
    if buf.size < 4 or buf[0] != 0xFF or buf[1] != 0xD8:
        return False
    for marker, i in _jpeg_segments(buf):
        if marker == 0xDA:
            return True
        if marker == 0xE1 and buf[i + 4:i + 8].tobytes() == b"Exif":
            return False
    return False


class FrameSource:
    """The frames of one camera.

    Parameters
    ----------
    path : path-like
        A folder of numbered images or a video file.
    frame_range : (int, int or None), optional
        Only frames ``start <= frame < stop`` (stop None: to the end).

    Raises
    ------
    FrameError
        The path is missing, a folder without numbered images, two images with one number, or a video
        OpenCV cannot open.
    """

    def __init__(self, path: str | os.PathLike, *, frame_range: tuple[int, int | None] | None = None):
        self.path = Path(path)
        if frame_range is not None:
            start, stop = frame_range
            if start < 0 or (stop is not None and stop <= start):
                raise FrameError(f"frame range: expected 0 <= start < stop, got {start}:{stop}")
        self.frame_range = frame_range
        self._files: dict[int, Path] | None = None
        self._video_count = 0
        if self.path.is_dir():
            self.kind = "images"
            files = numbered_images(self.path)
            self._files = {n: files[n] for n in sorted(files) if self._wanted(n)}
        elif self.path.is_file():
            if self.path.suffix.lower() not in VIDEO_SUFFIXES:
                raise FrameError(f"{self.path}: not a folder of images or a video ({', '.join(VIDEO_SUFFIXES)})")
            self.kind = "video"
            import cv2

            cap = cv2.VideoCapture(str(self.path))
            try:
                if not cap.isOpened():
                    raise FrameError(f"{self.path}: OpenCV cannot open this video")
                self._video_count = max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0)
            finally:
                cap.release()
        else:
            raise FrameError(f"{self.path}: no such folder or video")

    def _wanted(self, n: int) -> bool:
        if self.frame_range is None:
            return True
        start, stop = self.frame_range
        return n >= start and (stop is None or n < stop)

    @property
    def numbers(self) -> list[int] | None:
        """Frame numbers of a folder (sorted); None for a video (known only by reading it)."""
        return None if self._files is None else list(self._files)

    def __len__(self) -> int:
        """Number of frames (for a video: as its header says, within the range)."""
        if self._files is not None:
            return len(self._files)
        n = self._video_count
        if self.frame_range is not None:
            start, stop = self.frame_range
            n = max(0, (n if stop is None else min(n, stop)) - start)
        return n

    def check_frames(self) -> None:
        """A folder's frames are colour images of one size: a frame whose JPEG or PNG header gives another
        size than the first's, or a greyscale image, is refused before any is decoded (the headers only:
        other formats and videos are not checked here; `read_image` refuses a greyscale file it reads).

        Raises
        ------
        FrameError
            Naming the first frame of another size, and both sizes, or the first greyscale frame.
        """
        if self._files is None:
            return
        first = None
        for n, f in self._files.items():
            try:
                header = image_header(f)
            except OSError:
                continue  # read_image names it when the frame is read
            if header is None:
                continue
            if header.channels < 3:
                raise _grey(f, header.channels)
            size = (header.width, header.height)
            if first is None:
                first = (n, size)
            elif size != first[1]:
                raise FrameError(f"{f}: {size[0]} x {size[1]} px, frame {first[0]} {first[1][0]} x "
                                 f"{first[1][1]} px: the frames of one camera are of one size")

    def file(self, frame: int) -> Path:
        """The image file of `frame` (folders only)."""
        if self._files is None:
            raise FrameError(f"{self.path}: a video has no per-frame files")
        try:
            return self._files[frame]
        except KeyError:
            raise FrameError(f"{self.path}: no frame {frame}") from None

    def read(self, frame: int) -> np.ndarray:
        """Decode one frame of a folder."""
        return read_image(self.file(frame))

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        """(frame number, (H, W, 3) uint8 BGR image), in frame order, decoded here (see `prefetch`)."""
        if self._files is not None:
            for n, f in self._files.items():
                yield n, read_image(f)
            return
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        try:
            if not cap.isOpened():
                raise FrameError(f"{self.path}: OpenCV cannot open this video")
            start = 0 if self.frame_range is None else self.frame_range[0]
            stop = None if self.frame_range is None else self.frame_range[1]
            n = 0
            while stop is None or n < stop:
                if n < start:
                    ok = cap.grab()
                    img = None
                else:
                    ok, img = cap.read()
                if not ok:
                    break
                if img is not None:
                    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                        raise FrameError(f"{self.path}: frame {n} is not an 8-bit colour image")
                    yield n, img
                n += 1
        finally:
            cap.release()


_END = object()


def prefetch(frames, *, depth: int = 4) -> Iterator:
    """Iterate over `frames` (any iterable, e.g. a `FrameSource`) while a background thread reads ahead
    up to `depth` items. An exception in the reader is raised here, at the item where it happened; leaving
    the loop early stops the reader.
    """
    q: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
    stop = threading.Event()

    def reader() -> None:
        try:
            for item in frames:
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(_END)
        except BaseException as exc:  # handed to the consumer
            q.put(exc)

    t = threading.Thread(target=reader, name="rodtrack-frames", daemon=True)
    t.start()
    try:
        while True:
            item = q.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        while t.is_alive():
            try:
                q.get_nowait()
            except queue.Empty:
                pass
            t.join(timeout=0.05)
