"""Image decoders (mf360/_imageio.py, mf360/_png.py): every path gives cv2.imread's pixels, shards
do not depend on it."""

from __future__ import annotations

import hashlib
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from mf360 import _imageio, _png
from mf360._imageio import ImageError, read_rgb

needs_spng = pytest.mark.skipif(_imageio._pyspng() is None, reason="pyspng is not installed")
needs_numba = pytest.mark.skipif(_png.unfilter_kernel() is None, reason="numba is not installed")
DECODERS = ["auto", "mf360", "spng", "cv2"]


def available(name: str) -> bool:
    return {"mf360": _png.unfilter_kernel(), "spng": _imageio._pyspng()}.get(name, True) is not None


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


@pytest.mark.parametrize("name", DECODERS)
def test_every_decoder_gives_cv2_pixels_on_the_real_images(fisheye, real_dir, decoder, name):
    if not available(name):
        pytest.skip(f"the {name} decoder's package is not installed")
    decoder(name)
    image = read_rgb(fisheye)
    assert image.dtype == np.uint8 and image.shape == (1400, 1400, 3)
    np.testing.assert_array_equal(image, cv2_rgb(fisheye))
    perspective = real_dir / "samples" / "image_00_0000003000.png"  # the rectified image_00
    image = read_rgb(perspective)
    assert image.shape == (376, 1408, 3)
    np.testing.assert_array_equal(image, cv2_rgb(perspective))


@needs_numba
@pytest.mark.parametrize("rows", [1, 672, 1013, 1399, 1400, 5000])
def test_early_stop_decodes_the_top_rows_exactly(fisheye, decoder, inflate_with, rows):
    reference = cv2_rgb(fisheye)
    for name in ("auto", "mf360"):
        decoder(name)
        image = read_rgb(fisheye, rows=rows)
        top = min(rows, 1400)
        assert image.shape == reference.shape
        np.testing.assert_array_equal(image[:top], reference[:top])
        assert not image[top:].any()  # rows below were never decoded
    if available("spng"):
        decoder("spng")  # whole images only: `rows` is ignored
        np.testing.assert_array_equal(read_rgb(fisheye, rows=rows), reference)


def _paeth_spec(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The Paeth predictor as ISO 15948 sec. 9.4 writes it."""
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def _filtered_png(
    path: Path, image: np.ndarray, kind: int | np.ndarray, idat: bytes | None = None
) -> None:
    """Write an RGB PNG whose rows use filter `kind` (one for all, or one per row; ISO 15948
    sec. 9), built here; `idat`: image data to write instead of the compressed scanlines."""
    h, w, _ = image.shape
    kinds = np.broadcast_to(np.asarray(kind), (h,))[:, None]
    x = image.reshape(h, w * 3).astype(np.int32)
    left = np.pad(x, ((0, 0), (3, 0)))[:, :-3]
    up = np.pad(x, ((1, 0), (0, 0)))[:-1]
    upleft = np.pad(x, ((1, 0), (3, 0)))[:-1, :-3]
    pred = np.select(
        [kinds == 1, kinds == 2, kinds == 3, kinds == 4],
        [left, up, (left + up) // 2, _paeth_spec(left, up, upleft)],
        0,
    )
    rows = np.concatenate([kinds, (x - pred) % 256], axis=1).astype(np.uint8)

    def chunk(kind_: bytes, body: bytes) -> bytes:
        return (
            len(body).to_bytes(4, "big")
            + kind_
            + body
            + zlib.crc32(kind_ + body).to_bytes(4, "big")
        )

    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    if idat is None:
        idat = zlib.compress(rows.tobytes(), 6)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", idat[: len(idat) // 2])  # image data split over two chunks
        + chunk(b"IDAT", idat[len(idat) // 2 :])
        + chunk(b"IEND", b"")
    )


@pytest.mark.parametrize("kind", [0, 1, 2, 3, 4])
def test_every_png_filter_type(tmp_path, decoder, kind):
    rng = np.random.default_rng(kind)
    image = rng.integers(0, 256, (37, 29, 3), dtype=np.uint8)
    image[10:20] = np.arange(29 * 3, dtype=np.uint8).reshape(29, 3) * 3  # smooth rows too
    path = tmp_path / f"filter{kind}.png"
    _filtered_png(path, image, kind)
    np.testing.assert_array_equal(cv2_rgb(path), image)  # the test's encoder is right
    for name, rows in [("auto", None), ("auto", 17), ("mf360", 1), ("spng", None), ("cv2", None)]:
        if not available(name):
            continue
        decoder(name)
        out = read_rgb(path, rows=rows)
        top = rows or 37
        np.testing.assert_array_equal(out[:top], image[:top])


@needs_numba
def test_paeth_choice_matches_the_spec_for_every_byte_triple():
    values = np.arange(256, dtype=np.int32)
    a, b, c = np.meshgrid(values, values, values, indexing="ij", sparse=True)
    np.testing.assert_array_equal(_png.unfilter_kernel().paeth_table(values), _paeth_spec(a, b, c))


@needs_numba
@pytest.mark.parametrize("shape", [(1, 1), (2, 1), (1, 7), (64, 2), (41, 333)])
def test_mixed_filters_and_odd_sizes(tmp_path, decoder, shape):
    """Rows of random filter types (as real encoders mix them), 1-pixel rows and columns."""
    rng = np.random.default_rng(shape[0] * 1000 + shape[1])
    h, w = shape
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    image[h // 2 :] //= 4  # small values too: Paeth then picks each neighbour
    path = tmp_path / "mixed.png"
    _filtered_png(path, image, rng.integers(0, 5, h))
    decoder("mf360")
    np.testing.assert_array_equal(read_rgb(path), image)
    np.testing.assert_array_equal(read_rgb(path), cv2_rgb(path))
    top = max(1, h // 2)
    np.testing.assert_array_equal(read_rgb(path, rows=top)[:top], image[:top])


@pytest.fixture(params=["isal", "zlib"])
def inflate_with(request, monkeypatch):
    """mf360's decoder inflating with ISA-L, then with Python's zlib."""
    if request.param == "isal":
        module = pytest.importorskip("isal.isal_zlib", reason="isal is not installed")
    else:
        module = zlib
    monkeypatch.setattr(_png, "_inflate_module", lambda: module)
    return module


@needs_numba
def test_own_decoder_says_what_is_wrong(tmp_path, decoder, inflate_with):
    decoder("mf360")
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (12, 10, 3), dtype=np.uint8)
    kinds = np.full(12, 4)
    kinds[5] = 2

    def write(name: str, **kw) -> Path:
        path = tmp_path / name
        _filtered_png(path, image, kinds, **kw)
        return path

    png = write("good.png").read_bytes()  # its scanlines, to damage below
    good = zlib.decompress(
        b"".join(
            png[i + 8 : i + 8 + int.from_bytes(png[i : i + 4], "big")]
            for i in _chunk_offsets(png, b"IDAT")
        )
    )
    bad_filter = bytearray(good)
    bad_filter[5 * 31] = 7  # row 5's filter type byte
    stream = zlib.compress(good, 6)
    bad_adler = stream[:-4] + bytes(b ^ 0xFF for b in stream[-4:])
    cases = {
        write("filter.png", idat=zlib.compress(bytes(bad_filter))): "row 5 has filter type 7",
        write("short.png", idat=zlib.compress(good[: 7 * 31])): "ends after 7 of 12 rows",
        write("adler.png", idat=bad_adler): "does not inflate",
        write(
            "extra.png", idat=zlib.compress(good + b"\0" * 31)
        ): "does not end after the last row",
        write("garbage.png", idat=b"not a zlib stream"): "does not inflate",
    }
    for path, message in cases.items():
        with pytest.raises(ImageError, match=rf"{path.name}: .*corrupt PNG: .*{message}"):
            read_rgb(path)
    # Stopping early reads neither the rows below nor the end of the stream.
    top = read_rgb(tmp_path / "adler.png", rows=6)
    np.testing.assert_array_equal(top[:6], image[:6])
    np.testing.assert_array_equal(read_rgb(tmp_path / "filter.png", rows=5)[:5], image[:5])


def _chunk_offsets(data: bytes, kind: bytes) -> list[int]:
    """Byte offsets of the chunks of type `kind` in a PNG file."""
    pos, found = 8, []
    while pos < len(data):
        length = int.from_bytes(data[pos : pos + 4], "big")
        if data[pos + 4 : pos + 8] == kind:
            found.append(pos)
        pos += 12 + length
    return found


def test_without_numba_png_goes_to_pyspng_or_cv2(monkeypatch, fisheye, decoder):
    monkeypatch.setattr(_png, "unfilter_kernel", lambda: None)
    decoder("auto")
    np.testing.assert_array_equal(read_rgb(fisheye, rows=1013), cv2_rgb(fisheye))
    decoder("mf360")
    with pytest.raises(ValueError, match="needs numba"):
        read_rgb(fisheye)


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
        for dec in DECODERS:
            if not available(dec):
                continue
            decoder(dec)
            out = read_rgb(path, rows=5)
            assert out.dtype == np.uint8 and out.shape == (20, 30, 3)
            np.testing.assert_array_equal(out, cv2_rgb(path))


@pytest.mark.parametrize("name", DECODERS)
def test_bad_images_raise_image_error_naming_the_file(tmp_path, fisheye, decoder, name):
    if not available(name):
        pytest.skip(f"the {name} decoder's package is not installed")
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
    for name in ("cv2", "auto", "spng"):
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
    assert len(sums["cv2"]) >= 4 and sums["cv2"] == sums["auto"] == sums["spng"]


def test_a_bad_decoder_choice_stops_a_conversion_with_one_line(synth_world, tmp_path, decoder):
    from click.testing import CliRunner

    from mf360.cli import main

    decoder("nonsense")  # what MF360_IMAGE_DECODER=nonsense gives
    result = CliRunner().invoke(main, ["convert", str(synth_world), "--out", str(tmp_path / "o")])
    assert result.exit_code != 0 and "Traceback" not in result.output
    assert (
        "MF360_IMAGE_DECODER must be one of auto, mf360, spng, cv2, got 'nonsense'" in result.output
    )
    assert not (tmp_path / "o" / "manifest.json").exists()
