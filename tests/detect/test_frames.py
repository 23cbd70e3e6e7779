"""Frame decoding (`detect.frames.decode_image`, `read_image`): the pixels OpenCV gives, faster for JPEG."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from detect.frames import FrameError, decode_image, read_image


@pytest.fixture(scope="module")
def picture() -> np.ndarray:
    """A smooth colour picture with edges (what a JPEG encoder meets in a frame), 241 × 317 px."""
    rng = np.random.default_rng(7)
    yy, xx = np.mgrid[0:241, 0:317]
    img = np.stack([120 + 60 * np.sin(xx / 17.0), 140 + 50 * np.cos(yy / 11.0), 90 + 0.4 * xx], -1)
    img = img + rng.normal(0, 6, img.shape)
    cv2.line(img, (20, 30), (280, 200), (30, 200, 240), 9)
    cv2.circle(img, (160, 120), 40, (250, 40, 60), -1)
    return np.clip(img, 0, 255).astype(np.uint8)


def _jpeg(img: np.ndarray, *params: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, list(params))
    assert ok
    return buf.tobytes()


def _opencv(data: bytes) -> np.ndarray | None:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def _with_exif_orientation(data: bytes, orientation: int) -> bytes:
    """The JPEG with an APP1 Exif block (one IFD entry: Orientation) right after its SOI marker."""
    tiff = b"MM\x00\x2a\x00\x00\x00\x08" + struct.pack(">H", 1) + struct.pack(">HHII", 0x0112, 3, 1, orientation << 16)
    app1 = b"Exif\x00\x00" + tiff + b"\x00\x00\x00\x00"
    return data[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + data[2:]


@pytest.mark.parametrize("kind", ["420 q95", "444 q95", "q70", "progressive", "grey", "odd size"])
def test_jpeg_pixels_are_opencvs(picture, kind):
    img = picture[:239, :313] if kind == "odd size" else picture
    if kind == "grey":
        img = img[:, :, 1]
    params = {
        "420 q95": (cv2.IMWRITE_JPEG_QUALITY, 95),
        "444 q95": (cv2.IMWRITE_JPEG_QUALITY, 95, cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                    cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444),
        "q70": (cv2.IMWRITE_JPEG_QUALITY, 70),
        "progressive": (cv2.IMWRITE_JPEG_PROGRESSIVE, 1),
    }.get(kind, ())
    data = _jpeg(img, *params)
    got = decode_image(data)
    ref = _opencv(data)
    assert got.dtype == np.uint8 and got.shape == ref.shape == (*img.shape[:2], 3)
    assert np.array_equal(got, ref)
    assert np.array_equal(decode_image(np.frombuffer(data, np.uint8)), ref)


def test_plain_jpegs_take_the_fast_decoder(picture, monkeypatch):
    simplejpeg = pytest.importorskip("simplejpeg")
    calls = []
    real = simplejpeg.decode_jpeg
    monkeypatch.setattr(simplejpeg, "decode_jpeg", lambda *a, **k: calls.append(1) or real(*a, **k))
    data = _jpeg(picture)
    decode_image(data)
    assert calls == [1]
    # Exif data (OpenCV turns the image by its orientation) and other formats go to OpenCV
    decode_image(_with_exif_orientation(data, 1))
    decode_image(cv2.imencode(".png", picture)[1].tobytes())
    assert calls == [1]


def test_exif_orientation_is_applied_as_opencv_does(picture):
    data = _with_exif_orientation(_jpeg(picture), 6)
    got = decode_image(data)
    ref = _opencv(data)
    assert ref.shape == (picture.shape[1], picture.shape[0], 3)  # OpenCV turned it
    assert np.array_equal(got, ref)


@pytest.mark.parametrize("ext", [".png", ".bmp", ".tiff"])
def test_other_formats_are_opencvs(picture, ext):
    data = cv2.imencode(ext, picture)[1].tobytes()
    assert np.array_equal(decode_image(data), picture)


def test_truncated_corrupt_and_empty(picture):
    data = _jpeg(picture)
    cut = data[: len(data) // 2]
    ref = _opencv(cut)  # OpenCV decodes what it can of a cut file: so does decode_image
    got = decode_image(cut)
    assert (got is None) == (ref is None)
    if ref is not None:
        assert np.array_equal(got, ref)
    assert decode_image(b"\xff\xd8" + bytes(200)) is None
    assert decode_image(b"not an image at all") is None
    assert decode_image(b"") is None


def test_read_image_names_the_bad_file(picture, tmp_path):
    good = tmp_path / "000001.jpg"
    good.write_bytes(_jpeg(picture))
    assert np.array_equal(read_image(good), _opencv(good.read_bytes()))
    bad = tmp_path / "000002.jpg"
    bad.write_bytes(b"\xff\xd8garbage")
    with pytest.raises(FrameError, match="000002.jpg: not an image"):
        read_image(bad)
    with pytest.raises(FrameError, match="000003.jpg: image not found"):
        read_image(tmp_path / "000003.jpg")
    tiny = tmp_path / "000004.png"
    cv2.imwrite(str(tiny), picture[:4, :4])
    with pytest.raises(FrameError, match="000004.png: 4 x 4 px, too small"):
        read_image(tiny)


def test_image_size_and_a_folder_of_mixed_sizes(picture, tmp_path):
    """`image_header` reads a JPEG's or PNG's size from its header; `FrameSource.check_frames` refuses a folder
    whose frames differ in size, naming the first odd one (`rodtrack detect` and `process` check it)."""
    from detect.frames import FrameSource, image_header

    def image_size(path):
        header = image_header(path)
        return None if header is None else (header.width, header.height)

    h, w = picture.shape[:2]
    cv2.imwrite(str(tmp_path / "000001.jpg"), picture)
    cv2.imwrite(str(tmp_path / "000002.png"), picture)
    assert image_size(tmp_path / "000001.jpg") == (w, h) and image_size(tmp_path / "000002.png") == (w, h)
    (tmp_path / "000003.jpg").write_bytes((tmp_path / "000001.jpg").read_bytes()[:20])
    assert image_size(tmp_path / "000003.jpg") is None  # cut before its frame header: read_image names it
    FrameSource(tmp_path).check_frames()
    cv2.imwrite(str(tmp_path / "000004.jpg"), cv2.resize(picture, (w // 2, h // 2)))
    with pytest.raises(FrameError, match=f"000004.jpg: {w // 2} x {h // 2} px, frame 1 {w} x {h} px"):
        FrameSource(tmp_path).check_frames()
    FrameSource(tmp_path, frame_range=(1, 4)).check_frames()


@pytest.mark.parametrize("name, image", [
    ("000002.jpg", "grey"), ("000002.png", "grey"), ("000002.png", "grey alpha"),
    ("000002.png", "rgba"), ("000002.jpg", "colour"), ("000002.png", "16 bit")])
def test_greyscale_frames_are_refused(picture, tmp_path, name, image):
    """A greyscale JPEG or PNG (which OpenCV would decode to three equal channels, in which no rod colour is
    found) is refused by `read_image` and, before any frame is decoded, by `FrameSource.check_frames`,
    naming the file; colour with alpha and 16-bit colour are read as OpenCV converts them."""
    from detect.frames import FrameSource, image_header

    cv2.imwrite(str(tmp_path / "000001.jpg"), picture)
    opaque = np.full(picture.shape[:2], 255, np.uint8)
    img = {"grey": picture[:, :, 1], "grey alpha": np.dstack([picture[:, :, 1], opaque]),
           "rgba": np.dstack([picture, opaque]), "colour": picture,
           "16 bit": picture.astype(np.uint16) * 257}[image]
    path = tmp_path / name
    if image == "grey alpha":  # OpenCV writes no 2-channel PNG
        pytest.importorskip("PIL.Image").fromarray(img, "LA").save(path)
    else:
        assert cv2.imwrite(str(path), img)
    header = image_header(path)
    assert (header.width, header.height) == (picture.shape[1], picture.shape[0])
    if image in ("grey", "grey alpha"):
        assert header.channels == {"grey": 1, "grey alpha": 2}[image]
        with pytest.raises(FrameError, match=f"{name}: a greyscale image"):
            read_image(path)
        with pytest.raises(FrameError, match=f"{name}: a greyscale image"):
            FrameSource(tmp_path).check_frames()
    else:
        assert header.channels in (3, 4)
        FrameSource(tmp_path).check_frames()
        got = read_image(path)
        assert got.shape == picture.shape and got.dtype == np.uint8
        assert np.array_equal(got, cv2.imread(str(path), cv2.IMREAD_COLOR))


def test_a_greyscale_jpeg_whose_header_lies_past_64_kb_is_refused(picture, tmp_path):
    """Application segments (128 kB) before the frame header: `image_header` and `read_image` read on to it."""
    from detect.frames import image_header

    data = _jpeg(picture[:, :, 1])
    app2 = b"\xff\xe2" + struct.pack(">H", 65535) + bytes(65533)
    path = tmp_path / "000001.jpg"
    path.write_bytes(data[:2] + app2 + app2 + data[2:])
    assert image_header(path).channels == 1
    with pytest.raises(FrameError, match="a greyscale image"):
        read_image(path)
