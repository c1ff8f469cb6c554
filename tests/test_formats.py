"""The formats of the field: each test writes a tiny file to the published layout by hand
(UBO2003 zip, UTIA folder, UBO2014 DFMF / FMF / PVF bytes) and checks what is read against
the values it put there."""

from __future__ import annotations

import math
import struct
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
import torch

from btftorch import dfmf, formats, ubo2014
from btftorch.errors import BtfInputError
from btftorch.io import read_height, write_image
from btftorch.samplesets import SampleSet, read_sampleset, write_sampleset

# ----------------------------------------------------------------------------- UBO2003 zip

COLOURS = {  # member -> linear flat colour; the degrees are in the names
    "UBO_TEST/tv000_pv000/00000 tl000 pl000 tv000 pv000.jpg": (0.2, 0.5, 0.8),
    "UBO_TEST/tv030_pv030/00008 tl000 pl000 tv030 pv030.jpg": (0.9, 0.1, 0.3),
    "tl015_pl060_tv000_pv000.jpg": (0.05, 0.6, 0.4),
}


def _jpeg_bytes(tmp_path: Path, colour: tuple[float, float, float]) -> bytes:
    path = tmp_path / "scratch.jpg"
    write_image(path, torch.tensor(colour)[:, None, None].expand(3, 8, 8), bits=8)
    return path.read_bytes()


@pytest.fixture
def ubo_zip(tmp_path: Path) -> Path:
    path = tmp_path / "UBO_TEST.zip"
    with zipfile.ZipFile(path, "w") as archive:
        for name, colour in COLOURS.items():
            archive.writestr(name, _jpeg_bytes(tmp_path, colour))
        archive.writestr("UBO_TEST/readme.txt", "not an image")
        archive.writestr("UBO_TEST/preview.jpg", _jpeg_bytes(tmp_path, (1, 1, 1)))  # names no angles
        archive.writestr("__MACOSX/UBO_TEST/tv000_pv000/._00000 tl000 pl000 tv000 pv000.jpg", b"resource fork")
    return path


def test_ubo2003_zip_reads_angles_and_flat_colours(ubo_zip: Path, tmp_path: Path, monkeypatch) -> None:
    scratch = tmp_path / "scratch_dir"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    samples = formats.read_ubo2003_zip(ubo_zip)
    assert not any(scratch.iterdir())  # the decoding scratch files are gone
    assert samples.files == sorted(COLOURS)
    expected_deg = {
        "UBO_TEST/tv000_pv000/00000 tl000 pl000 tv000 pv000.jpg": (0, 0, 0, 0),
        "UBO_TEST/tv030_pv030/00008 tl000 pl000 tv030 pv030.jpg": (0, 0, 30, 30),
        "tl015_pl060_tv000_pv000.jpg": (15, 60, 0, 0),
    }
    for name, image, config in zip(samples.files, samples.images, samples.configs_degrees()):
        assert config.tolist() == pytest.approx(expected_deg[name])
        # sRGB 8-bit JPEG of a flat colour, decoded to linear: the colour, to JPEG precision.
        assert image.mean(dim=(1, 2)).tolist() == pytest.approx(COLOURS[name], abs=0.01)
    assert samples.images.dtype == torch.float32 and samples.images.shape == (3, 3, 8, 8)


def test_ubo2003_zip_picks_configurations_in_order(ubo_zip: Path) -> None:
    samples = formats.read_ubo2003_zip(ubo_zip, configs=[[15, 60, 0, 0], [0, 0, 30, 30]])
    assert samples.configs_degrees().flatten().tolist() == pytest.approx([15, 60, 0, 0, 0, 0, 30, 30])
    with pytest.raises(BtfInputError, match="no image of configuration 45"):
        formats.read_ubo2003_zip(ubo_zip, configs=[[45, 0, 0, 0]])


def test_read_capture_dispatches_zip(ubo_zip: Path) -> None:
    assert torch.equal(formats.read_capture(ubo_zip).images, formats.read_ubo2003_zip(ubo_zip).images)


def test_ubo2003_zip_refuses_bad_archives(tmp_path: Path) -> None:
    empty = tmp_path / "empty.zip"
    with zipfile.ZipFile(empty, "w") as archive:
        archive.writestr("readme.txt", "no images")
    with pytest.raises(BtfInputError, match="empty.zip.*no angle-named image"):
        formats.read_ubo2003_zip(empty)
    garbage = tmp_path / "garbage.zip"
    garbage.write_bytes(b"PK not really a zip")
    with pytest.raises(BtfInputError, match="garbage.zip"):
        formats.read_ubo2003_zip(garbage)
    with pytest.raises(BtfInputError, match="missing.zip.*does not exist"):
        formats.read_capture(tmp_path / "missing.zip")


# ----------------------------------------------------------------------------- UTIA


def _write_exr(path: Path, channels: dict[str, np.ndarray]) -> None:
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {k: np.ascontiguousarray(v) for k, v in channels.items()}) as exr:
        exr.write(str(path))


D65_WHITE_XYZ = (0.95047, 1.0, 1.08883)
SRGB_RED_XYZ = (0.4123908, 0.2126390, 0.0193308)  # the first column of the RGB -> XYZ matrix


@pytest.fixture
def utia_folder(tmp_path: Path) -> Path:
    folder = tmp_path / "utia"
    (folder / "tv000_pv000").mkdir(parents=True)
    (folder / "tv030_pv090").mkdir()
    write_image(folder / "tv000_pv000/tl000_pl000_tv000_pv000.png", torch.full((3, 4, 4), 0.25), bits=8)
    half_white = {c: np.full((4, 4), 0.5 * v, np.float16) for c, v in zip("XYZ", D65_WHITE_XYZ)}
    _write_exr(folder / "tv030_pv090/tl045_pl180_tv030_pv090.exr", half_white)
    red_in_rgb_channels = {c: np.full((4, 4), v, np.float32) for c, v in zip("RGB", SRGB_RED_XYZ)}
    _write_exr(folder / "tv030_pv090/tl060_pl030_tv030_pv090.exr", red_in_rgb_channels)
    return folder


def test_utia_reads_srgb_png_and_xyz_exr(utia_folder: Path) -> None:
    assert formats.is_utia(utia_folder)
    samples = formats.read_capture(utia_folder)  # dispatched: XYZ EXRs are not linear RGB
    assert samples.meta["format"] == "utia"
    by_config = {tuple(round(a) for a in c.tolist()): img for c, img in zip(samples.configs_degrees(), samples.images)}
    assert by_config[(0, 0, 0, 0)].mean(dim=(1, 2)).tolist() == pytest.approx([0.25] * 3, abs=0.005)
    assert by_config[(45, 180, 30, 90)].mean(dim=(1, 2)).tolist() == pytest.approx([0.5] * 3, abs=1e-3)
    assert by_config[(60, 30, 30, 90)].mean(dim=(1, 2)).tolist() == pytest.approx([1, 0, 0], abs=1e-4)


def test_xyz_matrix_maps_d65_white_to_unit_rgb() -> None:
    white = torch.tensor([0.3127 / 0.3290, 1.0, (1 - 0.3127 - 0.3290) / 0.3290], dtype=torch.float64)
    assert (formats.XYZ_TO_LINEAR_SRGB @ white).tolist() == pytest.approx([1, 1, 1], abs=1e-6)


def test_flat_canonical_folder_is_not_utia(tmp_path: Path) -> None:
    write_image(tmp_path / "tl000_pl000_tv000_pv000.png", torch.full((3, 2, 2), 0.5))
    assert not formats.is_utia(tmp_path)


# ----------------------------------------------------------------------------- UBO2014 .btf

LIGHTS = [(0.0, 0.0), (math.pi / 3, math.pi / 2)]  # (theta, phi) radians
VIEWS = [(0.0, 0.0), (math.pi / 4, math.pi)]
W, H, C, K = 3, 2, 3, 2
N_LV, N_PX = len(LIGHTS) * len(VIEWS), W * H


def _u32(*values: int) -> bytes:
    return struct.pack(f"<{len(values)}I", *values)


def _meta_block(*, cosine: bool) -> bytes:
    """read_meta_data.m, struct version 4: its size counts itself."""
    body = _u32(4) + b"".join(s.ljust(80, b"\0") for s in (b"test dome", b"sensor", b"led"))
    body += struct.pack("<4f", 100.0, 1.0, 1.0, 1.0) + _u32(int(cosine)) + _u32(6) + b"<xml/>"
    body += _u32(C) + b"".join(_u32(1) + c for c in (b"R", b"G", b"B"))
    return _u32(4 + len(body)) + body


def _sampling() -> bytes:
    lights = np.asarray(LIGHTS, "<f4").tobytes()
    return _u32(len(VIEWS)) + b"".join(struct.pack("<2f", *v) + _u32(len(LIGHTS)) + lights for v in VIEWS)


def _common(signature: bytes, *, cosine: bool = True) -> bytes:
    rotations = _u32(1) + np.eye(3, dtype="<f4").tobytes() if signature.endswith(b"R") else b""
    return signature + _meta_block(cosine=cosine) + _sampling() + _u32(W, H) + rotations


def _factors(u: np.ndarray, sxv: np.ndarray, dtype: str) -> bytes:
    """Scalar size, sizes, singular values, U and SxV, row-major."""
    size = np.dtype(dtype).itemsize
    return (
        bytes([size])
        + _u32(K, len(u), len(sxv))
        + np.ones(K, dtype).tobytes()
        + u.astype(dtype).tobytes()
        + (sxv.astype(dtype).tobytes())
    )


def _rand(*shape: int, seed: int) -> np.ndarray:
    # Halves hold these exactly: a half-float file must give the same numbers.
    return np.random.default_rng(seed).uniform(0.1, 0.9, shape).astype(np.float16).astype(np.float64)


def _expected(per_lv: np.ndarray, *, cosine_in_data: bool = True) -> torch.Tensor:
    """(nL * nV, C, H * W) values -> images view by view, lights fastest, with the cosine."""
    images = torch.from_numpy(per_lv.reshape(N_LV, C, H, W)).float()
    if not cosine_in_data:
        theta_l = torch.tensor([LIGHTS[i % len(LIGHTS)][0] for i in range(N_LV)])
        images = images * torch.cos(theta_l)[:, None, None, None]
    return images


def _dfmf(tmp_path: Path, *, cosine: bool, color_model: int = 0) -> tuple[Path, np.ndarray]:
    us, sxvs = [_rand(N_LV, K, seed=c) for c in range(C)], [_rand(N_PX, K, seed=10 + c) for c in range(C)]
    data = _u32(K) + struct.pack("<i", color_model) + struct.pack("<3f", 0, 0, 0) + np.eye(3, dtype="<f4").tobytes()
    data += b"".join(_factors(u, s, "<f2" if c == 0 else "<f4") for c, (u, s) in enumerate(zip(us, sxvs)))
    path = tmp_path / "sample_dfmf.btf"
    path.write_bytes(_common(b"!DFMF08FCR", cosine=cosine) + data)
    return path, np.stack([u @ s.T for u, s in zip(us, sxvs)], axis=1)  # (lv, c, pixel)


def test_dfmf_reconstructs_u_times_sxv(tmp_path: Path) -> None:
    path, per_lv = _dfmf(tmp_path, cosine=True)
    samples = formats.read_capture(path)
    assert samples.meta["variant"] == "DFMF"
    torch.testing.assert_close(samples.images, _expected(per_lv), rtol=1e-5, atol=1e-6)
    expected_configs = [(*LIGHTS[lv % 2], *VIEWS[lv // 2]) for lv in range(N_LV)]
    torch.testing.assert_close(samples.configs, torch.tensor(expected_configs, dtype=torch.float64), atol=1e-6, rtol=0)


def test_dfmf_multiplies_the_cosine_in_and_picks_lights_and_views(tmp_path: Path) -> None:
    path, per_lv = _dfmf(tmp_path, cosine=False)
    torch.testing.assert_close(
        ubo2014.read_ubo2014_btf(path).images, _expected(per_lv, cosine_in_data=False), rtol=1e-5, atol=1e-6
    )
    one = ubo2014.read_ubo2014_btf(path, lights=[1], views=[1])
    torch.testing.assert_close(one.images[0], _expected(per_lv, cosine_in_data=False)[3], rtol=1e-5, atol=1e-6)
    assert ubo2014.read_ubo2014_header(path)["views"][1].tolist() == pytest.approx([45, 180])


def test_dfmf_yuv_colour_model(tmp_path: Path) -> None:
    path, per_lv = _dfmf(tmp_path, cosine=True, color_model=1)
    yuv_to_rgb = np.array([[1, 0, 1.13983], [1, -0.39465, -0.5806], [1, 2.03211, 0]])
    rgb = np.einsum("rc,ncp->nrp", yuv_to_rgb, per_lv)
    torch.testing.assert_close(ubo2014.read_ubo2014_btf(path).images, _expected(rgb), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("signature", [b"!FMF12FCER", b"!FMF06FC"])
def test_fmf_reconstructs_either_orientation(tmp_path: Path, signature: bytes) -> None:
    extended = signature == b"!FMF12FCER"
    if extended:  # abrdfs stacked: rows channel + C * (light + nL * view); log data (drr 1)
        u, sxv = _rand(C * N_LV, K, seed=1), _rand(N_PX, K, seed=2)
        per_lv = np.exp((u @ sxv.T).reshape(N_LV, C, N_PX)) - ubo2014.DRR_EPS
        head = bytes([1]) + _u32(1)
    else:  # images stacked: rows channel + C * pixel, columns light + nL * view
        u, sxv = _rand(C * N_PX, K, seed=3), _rand(N_LV, K, seed=4)
        per_lv = (u @ sxv.T).reshape(N_PX, C, N_LV).transpose(2, 1, 0)
        head = b""
    path = tmp_path / "sample_fmf.btf"
    path.write_bytes(_common(signature) + head + _u32(K) + _factors(u, sxv, "<f4"))
    torch.testing.assert_close(ubo2014.read_ubo2014_btf(path).images, _expected(per_lv), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("legacy", [False, True])
def test_pvf_reconstructs_per_view_pca(tmp_path: Path, legacy: bool) -> None:
    per_lv = np.zeros((N_LV, C, N_PX))
    slots = b""
    for v in range(len(VIEWS)):  # light fields stacked: rows channel + C * light
        mean, basis, weights = _rand(C * 2, seed=v), _rand(C * 2, K, seed=5 + v), _rand(N_PX, K, seed=9 + v)
        per_lv[2 * v : 2 * v + 2] = (basis @ weights.T + mean[:, None]).reshape(2, C, N_PX)
        slots += bytes([4]) + _u32(K, N_PX, C * 2) + np.ones(K, "<f4").tobytes()
        slots += b"".join(a.astype("<f4").tobytes() for a in (mean, basis, weights))
    if legacy:
        head = b"!PVF06FC" + struct.pack("<i", 301074) + _u32(K, W, H, len(VIEWS)) + _sampling()
    else:
        head = _common(b"!PVF06FCR") + _u32(K, len(VIEWS))
    path = tmp_path / "sample_pvf.btf"
    path.write_bytes(head + slots)
    samples = ubo2014.read_ubo2014_btf(path)
    # The legacy layout has no meta data: no cosine flag, so the cosine is multiplied in.
    torch.testing.assert_close(samples.images, _expected(per_lv, cosine_in_data=not legacy), rtol=1e-5, atol=1e-5)


def test_ubo2014_refuses_bad_files(tmp_path: Path) -> None:
    path, _ = _dfmf(tmp_path, cosine=True)
    truncated = tmp_path / "truncated.btf"
    truncated.write_bytes(path.read_bytes()[:-7])
    with pytest.raises(BtfInputError, match="truncated.btf.*ends early"):
        ubo2014.read_ubo2014_btf(truncated)
    foreign = tmp_path / "foreign.btf"
    foreign.write_bytes(b"\x7fELF and so on")
    with pytest.raises(BtfInputError, match="foreign.btf.*unknown signature"):
        formats.read_capture(foreign)
    bdi = tmp_path / "bdi.btf"
    bdi.write_bytes(b"!BDIF06R2!" + bytes(64))
    with pytest.raises(BtfInputError, match="bdi.btf.*BDI variant is not supported"):
        ubo2014.read_ubo2014_btf(bdi)
    with pytest.raises(BtfInputError, match="missing.btf.*does not exist"):
        ubo2014.read_ubo2014_btf(tmp_path / "missing.btf")
    with pytest.raises(BtfInputError, match="2 light directions"):
        ubo2014.read_ubo2014_btf(path, lights=[2])


# ----------------------------------------------------------------------------- UBO2003 writer


def _flat_samples(degrees: list[tuple[float, ...]], colours: list[tuple[float, ...]]) -> SampleSet:
    images = torch.stack([torch.tensor(c)[:, None, None].expand(3, 8, 8) for c in colours]).float()
    return SampleSet(images=images, configs=torch.deg2rad(torch.tensor(degrees, dtype=torch.float64)))


def test_write_ubo2003_round_trip(tmp_path: Path) -> None:
    degrees = [(0, 0, 30, 30), (15.2, 60, 0, 0), (45, 449.8, 30, 30)]  # rounded to whole degrees
    colours = [(0.2, 0.5, 0.8), (0.9, 0.1, 0.3), (0.05, 0.6, 0.4)]
    names = formats.write_ubo2003(tmp_path / "out", _flat_samples(degrees, colours))
    assert names == [
        "tv030_pv030/00001 tl000 pl000 tv030 pv030.jpg",
        "tv000_pv000/00002 tl015 pl060 tv000 pv000.jpg",
        "tv030_pv030/00005 tl045 pl090 tv030 pv030.jpg",
    ]
    assert sorted(p.relative_to(tmp_path / "out").as_posix() for p in (tmp_path / "out").rglob("*.*")) == sorted(names)
    back = read_sampleset(tmp_path / "out")
    got = {tuple(round(a) for a in c.tolist()): img for c, img in zip(back.configs_degrees(), back.images)}
    for (tl, pl, tv, pv), colour in zip([(0, 0, 30, 30), (15, 60, 0, 0), (45, 90, 30, 30)], colours):
        assert got[(tl, pl, tv, pv)].mean(dim=(1, 2)).tolist() == pytest.approx(colour, abs=0.01)


def test_write_ubo2003_refuses_names_that_collide(tmp_path: Path) -> None:
    samples = _flat_samples([(10.2, 0, 0, 0), (9.8, 0, 0, 0)], [(0.5,) * 3] * 2)
    with pytest.raises(BtfInputError, match="both round to"):
        formats.write_ubo2003(tmp_path / "out", samples)
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- height maps


def test_read_height_16_bit_png_is_unit_value(tmp_path: Path) -> None:
    levels = torch.tensor([[0, 1, 32768, 65535]], dtype=torch.float32) / 65535
    write_image(tmp_path / "height.png", levels[None], bits=16, srgb=False)
    height = read_height(tmp_path / "height.png")
    assert height.shape == (1, 4)
    torch.testing.assert_close(height, levels, rtol=0, atol=1e-7)
    assert height[0, 3] == 1.0
    write_image(tmp_path / "rgb.png", torch.zeros(3, 2, 2), bits=16, srgb=False)
    with pytest.raises(BtfInputError, match="rgb.png.*one channel"):
        read_height(tmp_path / "rgb.png")


def test_a_ubo2003_archive_is_a_capture_the_command_takes(tmp_path: Path) -> None:
    """dataset=folder dataset.path=ARCHIVE.zip: checked, hashed and read as any capture."""
    from hydra import compose, initialize_config_module

    from btftorch import app, pipeline
    from btftorch.procedural import make_height
    from btftorch.render import render

    degrees = torch.tensor([[30.0, 0, 0, 0], [45, 90, 0, 0], [45, 180, 30, 0], [60, 270, 0, 0], [30, 135, 15, 90]])
    height = make_height("bumps", (16, 16), seed=0)
    images = render(height, torch.full((3, 16, 16), 0.5), torch.deg2rad(degrees)).images
    folder = tmp_path / "ubo"
    formats.write_ubo2003(folder, SampleSet(images=images, configs=torch.deg2rad(degrees)))
    archive = tmp_path / "capture.zip"
    with zipfile.ZipFile(archive, "w") as out:
        for path in sorted(folder.rglob("*.jpg")):
            out.write(path, path.relative_to(folder).as_posix())
    app.register_configs()
    overrides = ["dataset=folder", f"dataset.path={archive}", "stages=[dataset,hfs]", "solver.max_iter=3"]
    with initialize_config_module(version_base="1.3", config_module="btftorch.conf"):
        cfg = app.to_config(compose(config_name="config", overrides=overrides))
    figures = pipeline.run(cfg, tmp_path / "run")["stages"]
    assert figures["dataset"]["samples"] == 5 and figures["dataset"]["image_size"] == [16, 16]
    assert formats.format_shape(archive) == (5, 16, 16)
    assert (tmp_path / "run" / "hfs" / "height.exr").is_file()


# ----------------------------------------------------------------------------- UBO2014 DFMF writer

GRID_LIGHTS = [(0, 0), (30, 0), (30, 120), (30, 240), (60, 60), (60, 180)]  # degrees
GRID_VIEWS = [(0, 0), (30, 90), (45, 200), (60, 300)]
GRID_RANK, GRID_SIZE = 3, 16


def _low_rank_btf(*, noise: float = 0.0) -> SampleSet:
    """6 lights x 4 views x 16 x 16, view-major: per channel a rank-3 (light x view, pixel)
    matrix of positive values, the angular factors the same in every channel (so any colour
    rotation of the channels has that rank too), plus Gaussian noise of sigma ``noise``."""
    gen = torch.Generator().manual_seed(0)
    n_lv, n_px = len(GRID_LIGHTS) * len(GRID_VIEWS), GRID_SIZE * GRID_SIZE
    angular = torch.rand(1, n_lv, GRID_RANK, generator=gen) + 0.2
    spatial = torch.rand(C, GRID_RANK, n_px, generator=gen) / GRID_RANK
    values = (angular @ spatial).transpose(0, 1) + noise * torch.randn(n_lv, C, n_px, generator=gen)
    degrees = [(*light, *view) for view in GRID_VIEWS for light in GRID_LIGHTS]
    configs = torch.deg2rad(torch.tensor(degrees, dtype=torch.float64))
    return SampleSet(images=values.reshape(n_lv, C, GRID_SIZE, GRID_SIZE), configs=configs)


@pytest.fixture
def btf_folder(tmp_path: Path) -> Path:
    folder = tmp_path / "btf"
    write_sampleset(folder, _low_rank_btf())
    return folder


def test_dfmf_writer_is_exact_at_the_rank_and_read_by_the_reader(btf_folder: Path, tmp_path: Path) -> None:
    """Components = the rank of the three channels together and float32 factors: the existing
    reader gives the images back to float32 rounding, with the folder's configurations, lights
    fastest."""
    path = tmp_path / "exact.btf"
    size = dfmf.btf_to_dfmf(btf_folder, path, components=C * GRID_RANK, dtype="float32")
    assert size == path.stat().st_size
    samples = ubo2014.read_ubo2014_btf(path)
    truth = _low_rank_btf()
    assert samples.meta["variant"] == "DFMF" and samples.meta["cosine_flag"]
    torch.testing.assert_close(samples.images, truth.images, rtol=0, atol=2e-6)
    torch.testing.assert_close(samples.configs, truth.configs, rtol=0, atol=1e-6)
    header = ubo2014.read_ubo2014_header(path)
    assert (header["width"], header["height"], header["channels"]) == (GRID_SIZE, GRID_SIZE, C)
    assert dfmf.dfmf_error(btf_folder, path)["psnr_db"] > 110


def test_dfmf_writer_truncates_noise_within_the_stated_error(tmp_path: Path) -> None:
    """Rank 3 a channel plus noise of sigma 1e-3, kept to 9 components as float16 (the
    default): the error is about the noise (60 dB), the file a small share of the float32 folder."""
    folder = tmp_path / "noisy"
    write_sampleset(folder, _low_rank_btf(noise=1e-3))
    path = tmp_path / "noisy.btf"
    dfmf.btf_to_dfmf(folder, path, components=C * GRID_RANK)
    figures = dfmf.dfmf_error(folder, path)
    assert 55 < figures["psnr_db"] < 70
    folder_bytes = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
    assert figures["size_ratio"] == pytest.approx(path.stat().st_size / folder_bytes)
    assert figures["size_ratio"] < 0.1


def _write_views(path: Path, truth: SampleSet, components: int, asked: list[int] | None = None) -> None:
    n_l = len(GRID_LIGHTS)

    def images_of_view(v: int) -> torch.Tensor:
        if asked is not None:
            asked.append(v)
        return truth.images[v * n_l : (v + 1) * n_l]

    lights, views = (torch.deg2rad(torch.tensor(d, dtype=torch.float64)) for d in (GRID_LIGHTS, GRID_VIEWS))
    dfmf.write_ubo2014_dfmf(
        path, images_of_view, lights, views, components=components, height=GRID_SIZE, width=GRID_SIZE, dtype="float64"
    )


def test_dfmf_writer_streams_one_view_at_a_time(tmp_path: Path) -> None:
    """write_ubo2014_dfmf asks for each view once, in order; fewer components than the rank
    cost about what the best choice of that many costs: the strongest singular values of the
    three channels decorrelated by the first view's principal colour axes."""
    truth = _low_rank_btf(noise=0.05)
    asked: list[int] = []
    path = tmp_path / "six.btf"
    _write_views(path, truth, 6, asked)
    assert asked == list(range(len(GRID_VIEWS)))
    rgb = truth.images.double().flatten(2).transpose(0, 1)  # (C, light x view, pixel)
    matrix = dfmf._decorrelation(rgb[:, : len(GRID_LIGHTS)])
    torch.testing.assert_close(matrix @ matrix.T, torch.eye(C, dtype=torch.float64))
    s = torch.linalg.svdvals(torch.einsum("dc,cnp->dnp", matrix, rgb))
    best = float(rgb.square().sum() - s.flatten().square().sort(descending=True).values[:6].sum())
    got = float((ubo2014.read_ubo2014_btf(path).images.double() - truth.images.double()).pow(2).sum())
    assert best <= got * (1 + 1e-9) and got < 1.05 * best


def test_dfmf_writer_spends_components_on_the_luminance(tmp_path: Path) -> None:
    """A tinted material (rank 4 in luminance, one colour, a faint chroma noise): 4 components
    in all hold it to the noise, where a third of them to each of R, G and B could not."""
    gen = torch.Generator().manual_seed(1)
    n_lv, n_px = len(GRID_LIGHTS) * len(GRID_VIEWS), GRID_SIZE * GRID_SIZE
    luminance = (torch.rand(n_lv, 4, generator=gen) + 0.2) @ torch.rand(4, n_px, generator=gen) / 4
    tint = torch.tensor([0.8, 0.6, 0.4])[None, :, None]
    values = luminance[:, None] * tint + 1e-4 * torch.randn(n_lv, C, n_px, generator=gen)
    degrees = [(*light, *view) for view in GRID_VIEWS for light in GRID_LIGHTS]
    truth = SampleSet(
        images=values.reshape(n_lv, C, GRID_SIZE, GRID_SIZE),
        configs=torch.deg2rad(torch.tensor(degrees, dtype=torch.float64)),
    )
    path = tmp_path / "tinted.btf"
    _write_views(path, truth, 4)
    error = (ubo2014.read_ubo2014_btf(path).images.double() - truth.images.double()).square().mean()
    assert float(error) < 2e-8  # the noise: 1e-8 a value; a rank-4 luminance split 1-2-1 over RGB: 3-4e-4


def test_dfmf_random_access_equals_the_full_decode(btf_folder: Path, tmp_path: Path) -> None:
    path = tmp_path / "access.btf"
    dfmf.btf_to_dfmf(btf_folder, path, components=2)
    full = ubo2014.read_ubo2014_btf(path).images.reshape(len(GRID_VIEWS), len(GRID_LIGHTS), C, GRID_SIZE, GRID_SIZE)
    torch.testing.assert_close(ubo2014.read_ubo2014_image(path, 4, 2), full[2, 4], rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(ubo2014.read_ubo2014_texel(path, 5, 11), full[:, :, :, 5, 11], rtol=1e-6, atol=1e-7)
    with pytest.raises(BtfInputError, match="access.btf.*16 rows: index 16"):
        ubo2014.read_ubo2014_texel(path, 16, 0)


def test_dfmf_random_access_reads_bonn_files(tmp_path: Path) -> None:
    """A hand-written DFMF (YUV colour model, cosine not in the data): the same numbers as the
    full decode, so colour model and cosine are applied alike."""
    path, _ = _dfmf(tmp_path, cosine=False, color_model=1)
    full = ubo2014.read_ubo2014_btf(path).images.reshape(len(VIEWS), len(LIGHTS), C, H, W)
    torch.testing.assert_close(ubo2014.read_ubo2014_image(path, 1, 0), full[0, 1], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ubo2014.read_ubo2014_texel(path, 1, 2), full[:, :, :, 1, 2], rtol=1e-5, atol=1e-6)


def test_btf_to_dfmf_refuses_a_btf_off_the_grid(tmp_path: Path) -> None:
    samples = _low_rank_btf()
    folder = tmp_path / "holey"
    write_sampleset(folder, samples.subset(torch.arange(1, len(samples))))  # one configuration missing
    with pytest.raises(BtfInputError, match="holey.*not a full light x view grid"):
        dfmf.btf_to_dfmf(folder, tmp_path / "holey.btf", components=2)
    assert not (tmp_path / "holey.btf").exists()


def test_dfmf_writer_in_pixel_blocks_is_the_one_block_file(tmp_path: Path, monkeypatch) -> None:
    """The streaming SVD updates V a block of pixels at a time: blocks of 100 of the 256 pixels
    (a short last one) give the images of one block, to float64 rounding."""
    truth = _low_rank_btf(noise=0.01)
    _write_views(tmp_path / "one.btf", truth, 5)
    monkeypatch.setattr(dfmf, "_ROWS_PER_BLOCK", 100)
    _write_views(tmp_path / "blocks.btf", truth, 5)
    one, blocks = (ubo2014.read_ubo2014_btf(tmp_path / name).images for name in ("one.btf", "blocks.btf"))
    torch.testing.assert_close(blocks, one, rtol=0, atol=1e-12)
