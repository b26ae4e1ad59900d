"""EXR and PNG I/O: round trips, independent readers and writers in both directions,
damaged files, bad arguments.

Independent EXR references:

- OpenEXR's own Python bindings (``OpenEXR``, the reference C++ library): always run.
- OpenCV, with OPENCV_IO_ENABLE_OPENEXR=1 (set in conftest.py before cv2 is imported). The
  5.x wheels on PyPI are built without OpenEXR (getBuildInformation: "OpenEXR: NO"), hence
  the pin below 5 in pyproject.toml; the 4.x wheels have it (4.14: "build (ver 2.3.0)").
  Should a build without it be installed, these tests skip saying so. What OpenCV does
  with named channels, as tested below:

  - ``R``, ``G``, ``B`` come back as a 3-channel image in OpenCV's B, G, R order; with an
    ``A`` channel, 4 channels B, G, R, A (with IMREAD_UNCHANGED).
  - ``Y`` alone comes back as a single-channel (H, W) image, ``Y`` + ``A`` as 2 channels.
  - Other names (our ``D`` and ``W``) are ignored: a D, W, R, G, B frame reads as its
    texture only; a file with only D and W reads as ``None`` (nothing OpenCV understands).
    To look at D with OpenCV, write it under the name ``Y``.

PNG is checked against OpenCV (whose PNG support is always built) and imageio.
"""

from __future__ import annotations

import os

import cv2
import numpy as np
import OpenEXR
import pytest

import facesynth
from facesynth import FormatError, exr_info, read_exr, read_png, write_exr, write_png

COMPRESSIONS = ["zip", "piz", "zips", "rle", "none"]

opencv_exr = pytest.mark.skipif(
    not cv2.haveImageWriter("x.exr"),
    reason=f"OpenCV {cv2.__version__} is built without OpenEXR (PyPI 5.x wheels); 4.x wheels have it",
)


def _planes(rng, shape, names):
    return {n: (rng.standard_normal(shape) * 50).astype(np.float32) for n in names}


def _bits(a):
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)


def _leftovers(folder, keep):
    return sorted(p for p in os.listdir(folder) if p not in keep)


# --------------------------------------------------------------------------------------
# EXR round trips


@pytest.mark.parametrize("compression", COMPRESSIONS)
@pytest.mark.parametrize("shape", [(1, 1), (3, 7), (17, 5), (33, 64), (61, 47)])
def test_exr_round_trip_is_bitwise(tmp_path, compression, shape):
    rng = np.random.default_rng(1)
    planes = _planes(rng, shape, ["D", "W", "R", "G", "B"])
    planes["D"].flat[:: max(1, planes["D"].size // 3)] = np.nan
    planes["W"].flat[-1] = -0.0
    path = tmp_path / "f.exr"
    write_exr(path, planes, compression=compression)
    back = read_exr(path)
    assert list(back) == ["B", "D", "G", "R", "W"]  # alphabetical, as EXR stores them
    for name, plane in planes.items():
        assert back[name].dtype == np.float32 and back[name].shape == shape
        np.testing.assert_array_equal(_bits(back[name]), _bits(plane), err_msg=name)
    assert _leftovers(tmp_path, {"f.exr"}) == []


def test_exr_accepts_pairs_in_any_order_and_strided_arrays(tmp_path):
    rng = np.random.default_rng(2)
    texture = rng.random((20, 30, 3), dtype=np.float32)
    pairs = [("zeta", texture[..., 2]), ("B", texture[..., 0]), ("alpha", texture[::1, :, 1])]
    write_exr(tmp_path / "a.exr", pairs)
    back = read_exr(tmp_path / "a.exr")
    assert list(back) == ["B", "alpha", "zeta"]
    np.testing.assert_array_equal(back["B"], texture[..., 0])
    np.testing.assert_array_equal(back["alpha"], texture[..., 1])
    np.testing.assert_array_equal(back["zeta"], texture[..., 2])
    info = exr_info(tmp_path / "a.exr")
    assert info == {
        "shape": (20, 30),
        "channels": {"B": "float", "alpha": "float", "zeta": "float"},
        "compression": "zip",
        "tiled": False,
        "parts": 1,
    }


def test_exr_half_matches_numpy_float16(tmp_path):
    rng = np.random.default_rng(3)
    d = (rng.standard_normal((13, 9)) * 300).astype(np.float32)
    d[0, 0], d[1, 1], d[2, 2] = np.nan, 1e6, -1e-9
    write_exr(tmp_path / "h.exr", {"D": d}, half=True, compression="piz")
    assert exr_info(tmp_path / "h.exr")["channels"] == {"D": "half"}
    back = read_exr(tmp_path / "h.exr")["D"]
    with np.errstate(over="ignore"):
        expected = d.astype(np.float16).astype(np.float32)
    np.testing.assert_array_equal(back, expected)  # NaN == NaN for assert_array_equal
    assert np.isnan(back[0, 0]) and np.isposinf(back[1, 1])


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_exr_half_per_channel_keeps_the_others_float32(tmp_path, compression):
    rng = np.random.default_rng(31)
    planes = _planes(rng, (23, 17), ["D", "W", "R", "G", "B"])
    planes["D"][2:5, 3:6] = np.nan
    planes["R"][0, 0] = np.nan
    write_exr(tmp_path / "m.exr", planes, compression=compression, half=("W", "R", "G", "B"))
    assert exr_info(tmp_path / "m.exr")["channels"] == {"B": "half", "D": "float", "G": "half", "R": "half", "W": "half"}
    back = read_exr(tmp_path / "m.exr")
    np.testing.assert_array_equal(_bits(back["D"]), _bits(planes["D"]))
    for name in "WRGB":
        np.testing.assert_array_equal(back[name], planes[name].astype(np.float16).astype(np.float32))
    ref = OpenEXR.File(str(tmp_path / "m.exr"), separate_channels=True).channels()
    assert ref["D"].pixels.dtype == np.float32 and ref["R"].pixels.dtype == np.float16
    np.testing.assert_array_equal(ref["D"].pixels.view(np.uint32), planes["D"].view(np.uint32))
    np.testing.assert_array_equal(ref["G"].pixels, planes["G"].astype(np.float16))


def test_exr_half_names_are_checked(tmp_path):
    planes = {"D": np.zeros((3, 3), np.float32)}
    with pytest.raises(ValueError, match='no channel named "R"'):
        write_exr(tmp_path / "x.exr", planes, half=["R"])
    with pytest.raises(TypeError, match="half"):
        write_exr(tmp_path / "x.exr", planes, half="D")
    write_exr(tmp_path / "x.exr", planes, half=[])
    assert exr_info(tmp_path / "x.exr")["channels"] == {"D": "float"}
    assert _leftovers(tmp_path, {"x.exr"}) == []


def test_exr_overwrite_replaces_file(tmp_path):
    path = tmp_path / "f.exr"
    write_exr(path, {"A": np.zeros((4, 4), np.float32)})
    write_exr(path, {"B": np.ones((2, 3), np.float32)})
    assert list(read_exr(path)) == ["B"]
    assert _leftovers(tmp_path, {"f.exr"}) == []


# --------------------------------------------------------------------------------------
# OpenCV reads ours


@opencv_exr
def test_opencv_reads_our_texture_channels_as_bgr(tmp_path):
    rng = np.random.default_rng(4)
    planes = _planes(rng, (31, 45), ["D", "W", "R", "G", "B"])
    path = str(tmp_path / "frame.exr")
    write_exr(path, planes)
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    assert img is not None and img.dtype == np.float32 and img.shape == (31, 45, 3)
    np.testing.assert_array_equal(img[..., 0], planes["B"])
    np.testing.assert_array_equal(img[..., 1], planes["G"])
    np.testing.assert_array_equal(img[..., 2], planes["R"])


@opencv_exr
def test_opencv_reads_alpha_and_luminance(tmp_path):
    rng = np.random.default_rng(5)
    planes = _planes(rng, (16, 24), ["R", "G", "B", "A"])
    write_exr(tmp_path / "rgba.exr", planes, compression="piz")
    img = cv2.imread(str(tmp_path / "rgba.exr"), cv2.IMREAD_UNCHANGED)
    assert img.shape == (16, 24, 4)
    for k, name in enumerate("BGRA"):
        np.testing.assert_array_equal(img[..., k], planes[name])
    d = planes["R"]
    write_exr(tmp_path / "y.exr", {"Y": d}, compression="none")
    grey = cv2.imread(str(tmp_path / "y.exr"), cv2.IMREAD_UNCHANGED)
    assert grey.shape == (16, 24)
    np.testing.assert_array_equal(grey, d)


@opencv_exr
def test_opencv_reads_our_half_files(tmp_path):
    rng = np.random.default_rng(6)
    planes = _planes(rng, (10, 12), ["R", "G", "B"])
    write_exr(tmp_path / "h.exr", planes, half=True)
    img = cv2.imread(str(tmp_path / "h.exr"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(img[..., 2], planes["R"].astype(np.float16).astype(np.float32))


@opencv_exr
@pytest.mark.parametrize("compression", ["zip", "rle"])
def test_opencv_reads_frames_with_half_texture_and_float_d(tmp_path, compression):
    rng = np.random.default_rng(32)
    planes = _planes(rng, (14, 19), ["D", "W", "R", "G", "B"])
    write_exr(tmp_path / "m.exr", planes, half=("W", "R", "G", "B"), compression=compression)
    img = cv2.imread(str(tmp_path / "m.exr"), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.dtype == np.float32 and img.shape == (14, 19, 3)
    for k, name in enumerate("BGR"):
        np.testing.assert_array_equal(img[..., k], planes[name].astype(np.float16).astype(np.float32))


@opencv_exr
def test_opencv_ignores_d_and_w(tmp_path):
    d = np.full((8, 8), 90.0, np.float32)
    write_exr(tmp_path / "dw.exr", {"D": d, "W": np.ones_like(d)})
    assert cv2.imread(str(tmp_path / "dw.exr"), cv2.IMREAD_UNCHANGED) is None
    write_exr(tmp_path / "ya.exr", {"Y": d, "A": d + 1, "D": d + 2})
    ya = cv2.imread(str(tmp_path / "ya.exr"), cv2.IMREAD_UNCHANGED)
    assert ya.shape == (8, 8, 2) and (ya[..., 0] == 90).all() and (ya[..., 1] == 91).all()


# --------------------------------------------------------------------------------------
# The OpenEXR library reads ours and we read its files


@pytest.mark.parametrize("compression", COMPRESSIONS)
@pytest.mark.parametrize("half", [False, True])
def test_openexr_reads_our_frames(tmp_path, compression, half):
    rng = np.random.default_rng(14)
    planes = _planes(rng, (29, 53), ["D", "W", "R", "G", "B"])
    planes["D"][3:7, 5:9] = np.nan
    write_exr(tmp_path / "f.exr", planes, compression=compression, half=half)
    f = OpenEXR.File(str(tmp_path / "f.exr"), separate_channels=True)
    channels = f.channels()
    assert sorted(channels) == ["B", "D", "G", "R", "W"]
    expected_compression = {"zip": "ZIP", "piz": "PIZ", "zips": "ZIPS", "rle": "RLE", "none": "NO"}[compression]
    assert f.header()["compression"].name == f"{expected_compression}_COMPRESSION"
    for name, plane in planes.items():
        got = channels[name].pixels
        assert got.dtype == (np.float16 if half else np.float32)
        want = plane.astype(np.float16) if half else plane
        np.testing.assert_array_equal(got.view(np.uint16 if half else np.uint32), want.view(np.uint16 if half else np.uint32))


@pytest.mark.parametrize("zip_level", [1, 9])
@pytest.mark.parametrize("compression", ["zip", "zips"])
def test_openexr_reads_every_zip_level(tmp_path, zip_level, compression):
    rng = np.random.default_rng(18)
    d = (90 + rng.standard_normal((40, 33))).astype(np.float32)
    d[10:20, 5:15] = np.nan  # a hole: runs that deflate well
    write_exr(tmp_path / "z.exr", {"D": d, "W": np.isfinite(d).astype(np.float32)}, compression=compression, zip_level=zip_level)
    ref = OpenEXR.File(str(tmp_path / "z.exr"), separate_channels=True).channels()
    np.testing.assert_array_equal(ref["D"].pixels.view(np.uint32), d.view(np.uint32))
    assert (tmp_path / "z.exr").stat().st_size < 2 * d.nbytes  # it did compress
    with pytest.raises(ValueError, match="zip_level"):
        write_exr(tmp_path / "z.exr", {"D": d}, zip_level=10)


def _openexr_write(path, channels, **header):
    header.setdefault("type", OpenEXR.scanlineimage)
    header.setdefault("compression", OpenEXR.ZIP_COMPRESSION)
    OpenEXR.File(header, channels).write(str(path))


@pytest.mark.parametrize(
    "compression",
    ["NO", "RLE", "ZIPS", "ZIP", "PIZ", "PXR24", "B44", "B44A", "DWAA", "DWAB"],
)
def test_we_read_openexr_files(tmp_path, compression):
    rng = np.random.default_rng(15)
    shape = (45, 39)
    h = (rng.standard_normal(shape) * 10).astype(np.float16)
    f = (rng.standard_normal(shape) * 10).astype(np.float32)
    f[0, 0] = np.nan
    u = rng.integers(0, 2**24, shape).astype(np.uint32)
    _openexr_write(tmp_path / "o.exr", {"h": h, "f": f, "u": u}, compression=getattr(OpenEXR, f"{compression}_COMPRESSION"))
    back = read_exr(tmp_path / "o.exr")
    ref = OpenEXR.File(str(tmp_path / "o.exr"), separate_channels=True).channels()
    assert set(back) == {"f", "h", "u"}
    assert exr_info(tmp_path / "o.exr")["channels"] == {"f": "float", "h": "half", "u": "uint"}
    # lossy methods (PXR24 on float, B44 and DWA on half) must match what OpenEXR decodes
    np.testing.assert_array_equal(back["h"], ref["h"].pixels.astype(np.float32))
    np.testing.assert_array_equal(back["f"], ref["f"].pixels)
    np.testing.assert_array_equal(back["u"], ref["u"].pixels.astype(np.float32))


@pytest.mark.parametrize("mode", ["ONE_LEVEL", "MIPMAP_LEVELS", "RIPMAP_LEVELS"])
def test_we_read_tiled_openexr_files_at_full_resolution(tmp_path, mode):
    rng = np.random.default_rng(16)
    d = rng.random((37, 21), dtype=np.float32)
    tiles = OpenEXR.TileDescription()
    tiles.xSize, tiles.ySize, tiles.mode = 8, 8, getattr(OpenEXR, mode)
    _openexr_write(tmp_path / "t.exr", {"D": d}, type=OpenEXR.tiledimage, tiles=tiles)
    assert exr_info(tmp_path / "t.exr")["tiled"]
    np.testing.assert_array_equal(read_exr(tmp_path / "t.exr")["D"], d)


def test_we_read_offset_data_windows_and_the_first_part(tmp_path):
    rng = np.random.default_rng(17)
    d = rng.random((37, 21), dtype=np.float32)
    window = (np.array([5, 3], np.int32), np.array([25, 39], np.int32))
    display = (np.array([0, 0], np.int32), np.array([40, 40], np.int32))
    _openexr_write(tmp_path / "w.exr", {"D": d}, dataWindow=window, displayWindow=display)
    np.testing.assert_array_equal(read_exr(tmp_path / "w.exr")["D"], d)
    parts = [OpenEXR.Part({}, {"Z": d}), OpenEXR.Part({}, {"Z": d + 1})]
    OpenEXR.File(parts).write(str(tmp_path / "m.exr"))
    assert exr_info(tmp_path / "m.exr")["parts"] == 2
    np.testing.assert_array_equal(read_exr(tmp_path / "m.exr")["Z"], d)


def test_openexr_and_we_agree_on_what_is_damaged(tmp_path, frame_bytes):
    cut = tmp_path / "cut.exr"
    cut.write_bytes(frame_bytes[: len(frame_bytes) // 2])
    with pytest.raises(FormatError):
        read_exr(cut)
    with pytest.raises(Exception):
        OpenEXR.File(str(cut), separate_channels=True).channels()["D"].pixels.sum()


# --------------------------------------------------------------------------------------
# We read OpenCV's


@opencv_exr
@pytest.mark.parametrize("half", [False, True])
@pytest.mark.parametrize(
    "compression",
    [cv2.IMWRITE_EXR_COMPRESSION_ZIP, cv2.IMWRITE_EXR_COMPRESSION_PIZ, cv2.IMWRITE_EXR_COMPRESSION_NO,
     cv2.IMWRITE_EXR_COMPRESSION_RLE, cv2.IMWRITE_EXR_COMPRESSION_ZIPS],
)
def test_we_read_opencv_exr(tmp_path, half, compression):
    rng = np.random.default_rng(7)
    bgr = (rng.standard_normal((37, 29, 3)) * 10).astype(np.float32)
    bgr[3, 4, 1] = np.nan
    kind = cv2.IMWRITE_EXR_TYPE_HALF if half else cv2.IMWRITE_EXR_TYPE_FLOAT
    path = str(tmp_path / "cv.exr")
    assert cv2.imwrite(path, bgr, [cv2.IMWRITE_EXR_TYPE, kind, cv2.IMWRITE_EXR_COMPRESSION, compression])
    back = read_exr(path)
    assert set(back) == {"R", "G", "B"}
    assert set(exr_info(path)["channels"].values()) == {"half" if half else "float"}
    expected = bgr.astype(np.float16).astype(np.float32) if half else bgr
    np.testing.assert_array_equal(back["B"], expected[..., 0])
    np.testing.assert_array_equal(back["G"], expected[..., 1])
    np.testing.assert_array_equal(back["R"], expected[..., 2])
    assert np.isnan(back["G"][3, 4])


@opencv_exr
def test_we_read_opencv_grey_and_bgra(tmp_path):
    rng = np.random.default_rng(8)
    grey = rng.random((9, 11), dtype=np.float32)
    assert cv2.imwrite(str(tmp_path / "g.exr"), grey)
    back = read_exr(tmp_path / "g.exr")
    assert list(back) == ["Y"]
    np.testing.assert_array_equal(back["Y"], grey)
    bgra = rng.random((9, 11, 4), dtype=np.float32)
    assert cv2.imwrite(str(tmp_path / "a.exr"), bgra)
    back = read_exr(tmp_path / "a.exr")
    for k, name in enumerate("BGRA"):
        np.testing.assert_array_equal(back[name], bgra[..., k])


# --------------------------------------------------------------------------------------
# PNG


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("channels", [None, 3, 4])
def test_png_round_trip_and_opencv_reads_it(tmp_path, dtype, channels):
    rng = np.random.default_rng(9)
    shape = (23, 31) if channels is None else (23, 31, channels)
    image = rng.integers(0, np.iinfo(dtype).max, size=shape, endpoint=True).astype(dtype)
    path = tmp_path / "p.png"
    write_png(path, image)
    back = read_png(path)
    assert back.dtype == dtype
    np.testing.assert_array_equal(back, image)
    cv = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert cv.dtype == dtype
    if channels is None:
        np.testing.assert_array_equal(cv, image)
    elif channels == 3:
        np.testing.assert_array_equal(cv, image[..., ::-1])
    else:
        np.testing.assert_array_equal(cv, image[..., [2, 1, 0, 3]])
    assert _leftovers(tmp_path, {"p.png"}) == []


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_we_read_opencv_png(tmp_path, dtype):
    rng = np.random.default_rng(10)
    bgr = rng.integers(0, np.iinfo(dtype).max, size=(17, 19, 3), endpoint=True).astype(dtype)
    assert cv2.imwrite(str(tmp_path / "c.png"), bgr)
    np.testing.assert_array_equal(read_png(tmp_path / "c.png"), bgr[..., ::-1])
    grey = bgr[..., 0].copy()
    assert cv2.imwrite(str(tmp_path / "g.png"), grey)
    np.testing.assert_array_equal(read_png(tmp_path / "g.png"), grey)


def test_we_read_grey_alpha_png_from_imageio(tmp_path):
    # OpenCV cannot write a grey + alpha PNG; scikit-image (imageio) can.
    from skimage import io as skio

    ga = np.dstack([np.arange(12, dtype=np.uint8).reshape(3, 4) * 20, np.full((3, 4), 200, np.uint8)])
    skio.imsave(tmp_path / "ga.png", ga, check_contrast=False)
    np.testing.assert_array_equal(read_png(tmp_path / "ga.png"), ga)


# --------------------------------------------------------------------------------------
# Damaged and foreign files


@pytest.fixture
def frame_bytes(tmp_path):
    rng = np.random.default_rng(11)
    write_exr(tmp_path / "good.exr", _planes(rng, (48, 40), ["D", "W", "R", "G", "B"]))
    return (tmp_path / "good.exr").read_bytes()


@pytest.mark.parametrize("keep", [0, 3, 10, 100, 300, 0.5, 0.9, -1])
def test_truncated_exr_is_a_format_error(tmp_path, frame_bytes, keep):
    n = len(frame_bytes)
    cut = {0.5: n // 2, 0.9: (9 * n) // 10, -1: n - 1}.get(keep, keep)
    path = tmp_path / "cut.exr"
    path.write_bytes(frame_bytes[: int(cut)])
    with pytest.raises(FormatError, match="cut.exr"):
        read_exr(path)


def test_foreign_file_named_exr_is_a_format_error(tmp_path):
    cv2.imwrite(str(tmp_path / "x.png"), np.zeros((4, 4, 3), np.uint8))
    os.rename(tmp_path / "x.png", tmp_path / "x.exr")
    with pytest.raises(FormatError, match="not an OpenEXR file: it is a PNG image"):
        read_exr(tmp_path / "x.exr")
    (tmp_path / "t.exr").write_text("hello, world")
    with pytest.raises(FormatError, match="not an OpenEXR file"):
        read_exr(tmp_path / "t.exr")
    with pytest.raises(FormatError, match="not an OpenEXR file"):
        exr_info(tmp_path / "t.exr")


def test_corrupt_exr_is_a_format_error(tmp_path):
    yy, xx = np.mgrid[0:64, 0:64] / 64.0
    planes = {n: (np.sin(3 * xx + k) * np.cos(2 * yy)).astype(np.float32) for k, n in enumerate("DWRGB")}
    write_exr(tmp_path / "good.exr", planes, compression="zip")
    good = (tmp_path / "good.exr").read_bytes()
    rng = np.random.default_rng(12)
    # deflate streams carry a checksum: scrambled compressed pixels are caught
    for frac in (0.3, 0.6, 0.9):
        damaged = bytearray(good)
        start = int(len(damaged) * frac)
        damaged[start : start + 64] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
        (tmp_path / "bad.exr").write_bytes(bytes(damaged))
        with pytest.raises(FormatError, match="bad.exr: EXR file is corrupt"):
            read_exr(tmp_path / "bad.exr")
    # the chunk offset table (4 blocks of 16 lines) sits right before the first chunk
    chunks = 4
    table = next(
        p for p in range(8, 2000) if int.from_bytes(good[p : p + 8], "little") == p + 8 * chunks
    )
    damaged = bytearray(good)
    damaged[table + 8 : table + 16] = (2**40).to_bytes(8, "little")
    (tmp_path / "table.exr").write_bytes(bytes(damaged))
    with pytest.raises(FormatError, match="table.exr"):
        read_exr(tmp_path / "table.exr")
    # a damaged header
    damaged = bytearray(good)
    damaged[8:40] = b"\xff" * 32
    (tmp_path / "hdr.exr").write_bytes(bytes(damaged))
    with pytest.raises(FormatError, match="hdr.exr"):
        read_exr(tmp_path / "hdr.exr")
    # Uncompressed or PIZ pixels have no checksum in the format: like the OpenEXR library,
    # we cannot tell damaged values from real ones there.


def test_missing_files_are_os_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_exr(tmp_path / "absent.exr")
    with pytest.raises(FileNotFoundError):
        read_png(tmp_path / "absent.png")
    with pytest.raises(OSError):
        write_exr(tmp_path / "no" / "folder" / "a.exr", {"D": np.zeros((2, 2), np.float32)})
    with pytest.raises(OSError):
        write_png(tmp_path / "no" / "folder" / "a.png", np.zeros((2, 2), np.uint8))


def test_damaged_png_is_a_format_error(tmp_path):
    rng = np.random.default_rng(13)
    write_png(tmp_path / "a.png", rng.integers(0, 255, (40, 40, 3), dtype=np.uint8))
    data = (tmp_path / "a.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match="cut.png"):
        read_png(tmp_path / "cut.png")
    (tmp_path / "hdr.png").write_bytes(data[:20])
    with pytest.raises(FormatError):
        read_png(tmp_path / "hdr.png")
    write_exr(tmp_path / "e.exr", {"D": np.zeros((2, 2), np.float32)})
    os.rename(tmp_path / "e.exr", tmp_path / "e.png")
    with pytest.raises(FormatError, match="it is an OpenEXR image"):
        read_png(tmp_path / "e.png")


# --------------------------------------------------------------------------------------
# Bad arguments; nothing written after an error


def test_bad_exr_arguments_name_what_is_wrong(tmp_path):
    good = np.zeros((4, 5), np.float32)
    path = tmp_path / "a.exr"
    write_exr(path, {"OLD": good})
    cases = [
        ({"D": good.astype(np.float64)}, {}, TypeError, r"channels\['D'\].*float32"),
        ({"D": np.zeros((4, 5, 1), np.float32)}, {}, ValueError, r"channels\['D'\].*\(H, W\)"),
        ({"D": good, "W": np.zeros((4, 6), np.float32)}, {}, ValueError, "shape"),
        ({}, {}, ValueError, "at least one channel"),
        ([("D", good), ("D", good)], {}, ValueError, "twice"),
        ({"": good}, {}, ValueError, "empty"),
        ({"D": np.zeros((0, 5), np.float32)}, {}, ValueError, "empty"),
        ({"D": good}, {"compression": "b44"}, ValueError, "compression"),
        ([("D",)], {}, TypeError, r"channels\[0\]"),
        ("D", {}, TypeError, "channels"),
        ({"D": [[1.0]]}, {}, TypeError, r"channels\['D'\]"),
    ]
    for channels, kwargs, error, match in cases:
        with pytest.raises(error, match=match):
            write_exr(path, channels, **kwargs)
    assert list(read_exr(path)) == ["OLD"]
    assert _leftovers(tmp_path, {"a.exr"}) == []


def test_bad_png_arguments(tmp_path):
    with pytest.raises(TypeError, match="image: expected a uint8 or uint16"):
        write_png(tmp_path / "a.png", np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="channels"):
        write_png(tmp_path / "a.png", np.zeros((4, 4, 5), np.uint8))
    with pytest.raises(ValueError, match="image"):
        write_png(tmp_path / "a.png", np.zeros((4,), np.uint8))
    with pytest.raises(ValueError, match="image"):
        write_png(tmp_path / "a.png", np.zeros((0, 4), np.uint8))
    assert _leftovers(tmp_path, set()) == []


def test_exports():
    for name in ["write_exr", "read_exr", "exr_info", "write_png", "read_png", "Video3D"]:
        assert name in facesynth.__all__
