"""Image decoders (mf360/_imageio.py): every path gives cv2.imread's pixels, shards do not depend on it."""

from __future__ import annotations

import hashlib
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from mf360 import _imageio
from mf360._imageio import ImageError, read_rgb

needs_spng = pytest.mark.skipif(_imageio._pyspng() is None, reason="pyspng is not installed")


def cv2_rgb(path: Path) -> np.ndarray:
    """The reference: OpenCV's libpng decode, BGR -> RGB."""
    return cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1]


@pytest.fixture
def decoder(monkeypatch):
    def use(name: str) -> None:
        monkeypatch.setattr(_imageio, "DECODER", name)

    return use


@pytest.fixture(scope="module")
def fisheye(real_dir) -> Path:
    return real_dir / "samples" / "fisheye_image_02.png"


@pytest.mark.parametrize("name", ["auto", "spng", "cv2"])
def test_every_decoder_gives_cv2_pixels_on_the_real_fisheye(fisheye, decoder, name):
    if name != "cv2" and _imageio._pyspng() is None:
        pytest.skip("pyspng is not installed")
    decoder(name)
    image = read_rgb(fisheye)
    assert image.dtype == np.uint8 and image.shape == (1400, 1400, 3)
    np.testing.assert_array_equal(image, cv2_rgb(fisheye))


@needs_spng
@pytest.mark.parametrize("rows", [1, 672, 1013, 1399, 1400, 5000])
def test_early_stop_decodes_the_top_rows_exactly(fisheye, decoder, rows):
    decoder("auto")
    reference = cv2_rgb(fisheye)
    image = read_rgb(fisheye, rows=rows)
    top = min(rows, 1400)
    assert image.shape == reference.shape
    np.testing.assert_array_equal(image[:top], reference[:top])
    assert not image[top:].any()  # rows below were never decoded
    decoder("spng")  # forced whole-image decoding ignores `rows`
    np.testing.assert_array_equal(read_rgb(fisheye, rows=rows), reference)


def _filtered_png(path: Path, image: np.ndarray, kind: int) -> None:
    """Write an RGB PNG whose every row uses filter `kind` (ISO 15948 sec. 9), built here."""
    h, w, _ = image.shape
    x = image.reshape(h, w * 3).astype(np.int32)
    left = np.pad(x, ((0, 0), (3, 0)))[:, :-3]
    up = np.pad(x, ((1, 0), (0, 0)))[:-1]
    upleft = np.pad(x, ((1, 0), (3, 0)))[:-1, :-3]
    if kind == 0:
        pred = np.zeros_like(x)
    elif kind == 1:
        pred = left
    elif kind == 2:
        pred = up
    elif kind == 3:
        pred = (left + up) // 2
    else:
        p = left + up - upleft
        pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - upleft)
        pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, upleft))
    rows = np.concatenate([np.full((h, 1), kind), (x - pred) % 256], axis=1).astype(np.uint8)

    def chunk(kind_: bytes, body: bytes) -> bytes:
        return (
            len(body).to_bytes(4, "big")
            + kind_
            + body
            + zlib.crc32(kind_ + body).to_bytes(4, "big")
        )

    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    idat = zlib.compress(rows.tobytes(), 6)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", idat[: len(idat) // 2])  # image data split over two chunks
        + chunk(b"IDAT", idat[len(idat) // 2 :])
        + chunk(b"IEND", b"")
    )


@needs_spng
@pytest.mark.parametrize("kind", [0, 1, 2, 3, 4])
def test_every_png_filter_type(tmp_path, decoder, kind):
    rng = np.random.default_rng(kind)
    image = rng.integers(0, 256, (37, 29, 3), dtype=np.uint8)
    image[10:20] = np.arange(29 * 3, dtype=np.uint8).reshape(29, 3) * 3  # smooth rows too
    path = tmp_path / f"filter{kind}.png"
    _filtered_png(path, image, kind)
    np.testing.assert_array_equal(cv2_rgb(path), image)  # the test's encoder is right
    for name, rows in [("auto", None), ("auto", 17), ("spng", None), ("cv2", None)]:
        decoder(name)
        out = read_rgb(path, rows=rows)
        top = rows or 37
        np.testing.assert_array_equal(out[:top], image[:top])


def test_other_png_layouts_and_jpeg_take_cv2(tmp_path, decoder):
    """Grey, 16-bit, alpha and JPEG images: the same pixels as cv2.imread, whatever the decoder."""
    rng = np.random.default_rng(1)
    bgr = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    images = {
        "grey.png": bgr[..., 0],
        "deep.png": rng.integers(0, 65536, (20, 30, 3), dtype=np.uint16),
        "alpha.png": np.dstack([bgr, bgr[..., :1]]),
        "photo.jpg": bgr,
    }
    for name, array in images.items():
        path = tmp_path / name
        assert cv2.imwrite(str(path), array)
        for dec in ("auto", "spng", "cv2"):
            decoder(dec)
            out = read_rgb(path, rows=5)
            assert out.dtype == np.uint8 and out.shape == (20, 30, 3)
            np.testing.assert_array_equal(out, cv2_rgb(path))


@pytest.mark.parametrize("name", ["auto", "spng", "cv2"])
def test_bad_images_raise_image_error_naming_the_file(tmp_path, fisheye, decoder, name):
    decoder(name)
    data = fisheye.read_bytes()
    truncated = tmp_path / "truncated.png"
    truncated.write_bytes(data[:200])
    crc = tmp_path / "crc.png"
    damaged = bytearray(data)
    damaged[100] ^= 0xFF  # inside the first IDAT chunk: its CRC no longer matches
    crc.write_bytes(bytes(damaged))
    for path in (truncated, crc, tmp_path / "missing.png", tmp_path / "empty.png"):
        if path.name == "empty.png":
            path.write_bytes(b"")
        with pytest.raises(ImageError, match=path.name):
            read_rgb(path, rows=1013)
    decoder("nonsense")
    with pytest.raises(ValueError, match="MF360_IMAGE_DECODER"):
        read_rgb(fisheye)


@needs_spng
def test_converted_shards_do_not_depend_on_the_decoder(synth_world, tmp_path, decoder):
    from mf360.shards.convert import ConvertConfig, run_conversion

    sums = {}
    for name in ("cv2", "auto"):
        decoder(name)
        out = tmp_path / name
        for mode in ("crop", "panorama"):
            run_conversion(
                ConvertConfig(
                    root=synth_world,
                    out_dir=out / mode,
                    width=256,
                    camera_mode=mode,
                    workers=1,
                    rows_per_shard=4,
                )
            )
        sums[name] = {
            p.relative_to(out).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.glob("*/*/shard-*.parquet"))
        }
    assert len(sums["cv2"]) >= 4 and sums["cv2"] == sums["auto"]
