"""Tests of btftorch.io: image files, sample-set folders, bad input."""

import json
import math
import os
from pathlib import Path

import pytest
import torch

from btftorch import io, samplesets
from btftorch.conventions import MANIFEST_FORMAT
from btftorch.errors import BtfInputError

# The real captures under $BTFTORCH_DATA (default ./data); the test skips where they are absent.
RTI_ITEM1 = Path(os.environ.get("BTFTORCH_DATA", "data")) / "rti" / "item1"

# Largest linear error of one sRGB quantisation step: half a step times the curve's slope
# (d linear / d srgb <= 2.4 / 1.055 on [0, 1]).
SLOPE = 2.4 / 1.055


def rand_image(c=3, h=6, w=5, seed=0):
    return torch.rand((c, h, w), generator=torch.Generator().manual_seed(seed))


def make_set(n_configs, c=3, h=4, w=5, light=False, mask=False):
    configs = torch.deg2rad(torch.tensor(n_configs, dtype=torch.float64))
    images = torch.rand((len(n_configs), c, h, w), generator=torch.Generator().manual_seed(1))
    return samplesets.SampleSet(
        images=images,
        configs=configs,
        light_intensity=torch.rand(len(n_configs), 3) + 0.5 if light else None,
        mask=torch.rand(h, w) > 0.5 if mask else None,
    )


# ----------------------------------------------------------------------------- EXR


@pytest.mark.parametrize("c", [1, 3, 4])
def test_exr_round_trip_exact(tmp_path, c):
    image = rand_image(c) * 100 - 20
    io.write_exr(tmp_path / "a.exr", image)
    back = io.read_exr(tmp_path / "a.exr")
    assert back.dtype == torch.float32 and back.shape == image.shape
    assert torch.equal(back, image)


@pytest.mark.parametrize("compress", [True, False])
def test_exr_compression_is_lossless_and_named_in_the_header(tmp_path, compress):
    image = rand_image(3)
    io.write_exr(tmp_path / "c.exr", image, compress=compress)
    assert torch.equal(io.read_exr(tmp_path / "c.exr"), image)
    with io.OpenEXR.File(str(tmp_path / "c.exr")) as exr:
        found = exr.header()["compression"]
    assert found == (io.OpenEXR.ZIP_COMPRESSION if compress else io.OpenEXR.NO_COMPRESSION)


def test_exr_half_round_trip(tmp_path):
    image = rand_image() * 1000
    io.write_exr(tmp_path / "h.exr", image, half=True)
    back = io.read_exr(tmp_path / "h.exr")
    assert back.dtype == torch.float32
    assert torch.allclose(back, image, rtol=2**-11, atol=0)
    assert torch.equal(back, image.half().float())


def test_exr_non_contiguous_tensor(tmp_path):
    hwc = torch.arange(4 * 5 * 3, dtype=torch.float32).reshape(4, 5, 3)
    image = hwc.permute(2, 0, 1)  # (3, 4, 5), not contiguous
    assert not image.is_contiguous()
    io.write_exr(tmp_path / "p.exr", image)
    back = io.read_exr(tmp_path / "p.exr")
    assert torch.equal(back, image.contiguous())
    assert back[1, 2, 3].item() == hwc[2, 3, 1].item()


def test_exr_half_overflow_refused(tmp_path):
    image = torch.ones(1, 2, 2)
    image[0, 1, 1] = 70000.0
    with pytest.raises(ValueError, match="half"):
        io.write_exr(tmp_path / "o.exr", image, half=True)
    assert list(tmp_path.iterdir()) == []


def test_height_and_albedo(tmp_path):
    height = torch.randn(7, 9)
    albedo = rand_image(3, 7, 9)
    io.write_height(tmp_path / "height.exr", height)
    io.write_albedo(tmp_path / "albedo.exr", albedo)
    assert torch.equal(io.read_height(tmp_path / "height.exr"), height)
    assert torch.equal(io.read_albedo(tmp_path / "albedo.exr"), albedo)
    with pytest.raises(BtfInputError, match="albedo.exr"):
        io.read_height(tmp_path / "albedo.exr")


def test_exr_missing_and_corrupt(tmp_path):
    with pytest.raises(BtfInputError, match="nope.exr"):
        io.read_exr(tmp_path / "nope.exr")
    (tmp_path / "bad.exr").write_bytes(b"not an exr at all")
    with pytest.raises(BtfInputError, match="bad.exr"):
        io.read_exr(tmp_path / "bad.exr")


# ----------------------------------------------------------------------------- PNG, JPEG, TIFF


def test_srgb_known_values():
    s = torch.tensor([0.0, 0.04045, 0.5, 1.0])
    lin = io.srgb_to_linear(s)
    assert lin[2].item() == pytest.approx(0.214041, abs=1e-6)
    assert lin[1].item() == pytest.approx(0.04045 / 12.92, abs=1e-9)
    assert lin[0].item() == 0.0 and lin[3].item() == pytest.approx(1.0)
    assert torch.allclose(io.linear_to_srgb(lin), s, atol=1e-6)


def test_read_image_decodes_srgb(tmp_path):
    # A stored 8-bit value 128 is sRGB 128/255, read back as its linear value.
    io.write_image(tmp_path / "g.png", torch.full((1, 2, 2), 128 / 255), bits=8, srgb=False)
    lin = io.read_image(tmp_path / "g.png")
    expected = ((128 / 255 + 0.055) / 1.055) ** 2.4
    assert torch.allclose(lin, torch.full((1, 2, 2), expected), atol=1e-6)
    raw = io.read_image(tmp_path / "g.png", srgb=False)
    assert torch.allclose(raw, torch.full((1, 2, 2), 128 / 255), atol=1e-7)


@pytest.mark.parametrize("ext", ["png", "tif", "tiff"])
@pytest.mark.parametrize("bits", [8, 16])
def test_png_tiff_round_trip(tmp_path, ext, bits):
    image = rand_image(3)
    path = tmp_path / f"a.{ext}"
    io.write_image(path, image, bits=bits)
    back = io.read_image(path)
    assert back.shape == image.shape and back.dtype == torch.float32
    step = 1 / (2**bits - 1)
    assert (back - image).abs().max().item() <= 0.5 * step * SLOPE + 1e-6


def test_write_image_clamps(tmp_path):
    image = torch.tensor([[[-1.0, 0.5, 2.0]]])
    io.write_image(tmp_path / "c.png", image, bits=16)
    back = io.read_image(tmp_path / "c.png")
    assert back[0, 0, 0].item() == 0.0 and back[0, 0, 2].item() == pytest.approx(1.0)


def test_jpeg_round_trip_loose(tmp_path):
    # Smooth content: JPEG's error stays small there.
    ramp = torch.linspace(0.1, 0.9, 16)
    image = torch.stack([ramp[None, :].expand(16, 16), ramp[:, None].expand(16, 16), torch.full((16, 16), 0.5)])
    io.write_any(tmp_path / "j.jpg", image)
    back = io.read_any(tmp_path / "j.jpg")
    assert back.shape == image.shape
    assert (back - image).abs().mean().item() < 0.02


def test_any_unknown_extension(tmp_path):
    with pytest.raises(BtfInputError, match="a.bmp"):
        io.write_any(tmp_path / "a.bmp", rand_image())
    (tmp_path / "b.gif").write_bytes(b"GIF89a")
    with pytest.raises(BtfInputError, match="b.gif"):
        io.read_any(tmp_path / "b.gif")


def test_read_image_corrupt(tmp_path):
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage garbage")
    with pytest.raises(BtfInputError, match="bad.png"):
        io.read_image(tmp_path / "bad.png")


# ----------------------------------------------------------------------------- atomic write


def test_atomic_write_leaves_nothing_on_error(tmp_path):
    target = tmp_path / "sub" / "x.exr"
    with pytest.raises(RuntimeError, match="boom"):
        with io.atomic_write(target) as tmp:
            # hidden and without the image extension: no glob of the outputs sees it
            assert Path(tmp).parent == target.parent and Path(tmp).name.startswith(".")
            Path(tmp).write_bytes(b"partial")
            assert not tmp.endswith(".exr") and not list(target.parent.glob("*.exr"))
            raise RuntimeError("boom")
    assert list((tmp_path / "sub").iterdir()) == []


class FailingOutput:
    """Stands in for an OpenImageIO writer that leaves a partial file and reports failure."""

    @staticmethod
    def create(name):
        return FailingOutput()

    def open(self, name, spec):
        Path(name).write_bytes(b"partial")
        return True

    def write_image(self, pixels):
        return False

    def geterror(self):
        return "disk full"

    def close(self):
        return True


def test_write_image_failure_keeps_old_file(tmp_path, monkeypatch):
    target = tmp_path / "x.png"
    io.write_image(target, torch.zeros(1, 2, 2))
    before = target.read_bytes()
    monkeypatch.setattr(io.oiio, "ImageOutput", FailingOutput)
    with pytest.raises(OSError, match=r"x\.png.*disk full"):
        io.write_image(target, torch.ones(1, 2, 2))
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["x.png"]


# ----------------------------------------------------------------------------- sample sets


CONFIGS = [[0, 0, 0, 0], [7.5, 33.25, 15, 90], [45, 180, 30, 330], [75, 359.5, 60, 0.125]]


def test_sampleset_round_trip_exr(tmp_path):
    samples = make_set(CONFIGS, light=True, mask=True)
    samples.meta = {"source": "test"}
    samplesets.write_sampleset(tmp_path / "set", samples, meta={"run": 3})
    back = samplesets.read_sampleset(tmp_path / "set")
    assert len(back) == 4
    assert torch.equal(back.images, samples.images)
    assert (back.configs - samples.configs).abs().max().item() < 1e-9
    assert torch.allclose(back.configs_degrees(), torch.tensor(CONFIGS, dtype=torch.float64), atol=1e-9)
    assert torch.equal(back.light_intensity, samples.light_intensity)
    assert torch.equal(back.mask, samples.mask)
    assert back.space == "rectified"
    assert "tl7.5_pl33.25_tv015_pv090.exr" in back.files
    manifest = json.loads((tmp_path / "set" / "manifest.json").read_text())
    assert manifest["format"] == MANIFEST_FORMAT and manifest["color_space"] == "linear"
    assert manifest["meta"] == {"source": "test", "width": 5, "height": 4, "channels": 3, "run": 3}
    assert back.meta == manifest["meta"]


@pytest.mark.parametrize("ext", ["png", "tif"])
def test_sampleset_round_trip_srgb(tmp_path, ext):
    samples = make_set(CONFIGS)
    samplesets.write_sampleset(tmp_path, samples, ext=ext, bits=16)
    back = samplesets.read_sampleset(tmp_path)
    assert json.loads((tmp_path / "manifest.json").read_text())["color_space"] == "srgb"
    assert (back.images - samples.images).abs().max().item() <= 0.5 / 65535 * SLOPE + 1e-6
    assert (back.configs - samples.configs).abs().max().item() < 1e-9
    assert back.light_intensity is None and back.mask is None


def test_sampleset_camera_space_and_linear_png(tmp_path):
    # A manifest saying linear: PNG values are taken as stored.
    io.write_image(tmp_path / "a.png", torch.full((1, 2, 2), 0.5), bits=16, srgb=False)
    manifest = {
        "format": MANIFEST_FORMAT,
        "color_space": "linear",
        "space": "camera",
        "samples": [{"file": "a.png", "theta_l": 10, "phi_l": 20, "theta_v": 30, "phi_v": 40}],
    }
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    back = samplesets.read_sampleset(tmp_path)
    assert back.space == "camera"
    assert torch.allclose(back.images, torch.full((1, 1, 2, 2), 0.5), atol=1e-5)
    assert back.configs_degrees()[0].tolist() == pytest.approx([10, 20, 30, 40])


def test_sampleset_name_collision(tmp_path):
    samples = make_set([[10, 20, 0, 0], [10, 20, 0, 0]])
    with pytest.raises(ValueError, match="same"):
        samplesets.write_sampleset(tmp_path, samples)
    assert list(tmp_path.iterdir()) == []


def test_angle_named_folder(tmp_path):
    image = rand_image(3, 4, 5)
    named = {
        "tl045_pl090_tv000_pv000.exr": (45, 90, 0, 0),
        "pv010-tv020-pl030-tl040.exr": (40, 30, 20, 10),
        "tv030_pv030/00008 tl000 pl000 tv030 pv030.exr": (0, 0, 30, 30),
        "tv060_pv120/x_tl7.5_pl12.25.exr": (7.5, 12.25, 60, 120),
    }
    for rel in named:
        io.write_exr(tmp_path / rel, image)
    io.write_height(tmp_path / "height.exr", torch.zeros(4, 5))
    io.write_albedo(tmp_path / "albedo.exr", image)
    (tmp_path / "notes.txt").write_text("not an image")
    back = samplesets.read_sampleset(tmp_path)
    assert back.files == sorted(named)
    expected = torch.tensor([named[f] for f in back.files], dtype=torch.float64)
    assert torch.allclose(back.configs, torch.deg2rad(expected), atol=1e-12)
    assert back.images.shape == (4, 3, 4, 5)


def test_angle_named_mask_and_mask_argument(tmp_path):
    io.write_exr(tmp_path / "tl010_pl000_tv000_pv000.exr", rand_image(3, 3, 4))
    m = torch.zeros(1, 3, 4)
    m[0, 1, 2] = 1
    io.write_image(tmp_path / "mask.png", m, srgb=False)
    assert samplesets.read_sampleset(tmp_path).mask.nonzero().tolist() == [[1, 2]]
    io.write_image(tmp_path / "valid.png", 1 - m, srgb=False)
    back = samplesets.read_sampleset(tmp_path, mask=tmp_path / "valid.png")
    assert back.mask.dtype == torch.bool and back.mask.sum().item() == 11 and not back.mask[1, 2]


def write_rti(folder, vectors, names=None, count=None):
    names = names or [f"image{i:02d}.png" for i in range(len(vectors))]
    for i, name in enumerate(names):
        io.write_image(folder / name, torch.full((3, 3, 4), 0.1 * (i + 1)), bits=16)
    lines = [str(len(vectors) if count is None else count)]
    lines += [f"{n} {x} {y} {z}" for n, (x, y, z) in zip(names, vectors)]
    (folder / "dirs.lp").write_text("\n".join(lines) + "\n")


def test_rti_folder(tmp_path):
    s = math.sqrt(0.5)
    # Unnormalised vectors on purpose: (0, 0, 2) is the pole, (1, 0, 1) is theta 45 phi 0, ...
    vectors = [(0, 0, 2), (1, 0, 1), (0, 2 * s, 2 * s), (-0.5, 0, 0.5 * math.sqrt(3)), (0, -1, 1)]
    write_rti(tmp_path, vectors)
    back = samplesets.read_sampleset(tmp_path)
    expected = [[0, 0], [45, 0], [45, 90], [30, 180], [45, 270]]
    deg = back.configs_degrees()
    assert torch.allclose(deg[:, :2], torch.tensor(expected, dtype=torch.float64), atol=1e-9)
    assert torch.equal(deg[:, 2:], torch.zeros(5, 2, dtype=torch.float64))
    assert back.files == [f"image{i:02d}.png" for i in range(5)]
    assert torch.allclose(back.images[:, 0, 0, 0], torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5]), atol=1e-4)


def test_rti_item1():
    if not RTI_ITEM1.is_dir():
        pytest.skip(f"{RTI_ITEM1} not present")
    back = samplesets.read_sampleset(RTI_ITEM1)
    assert len(back) == 60
    assert back.images.shape == (60, 3, 439, 487)  # 487 wide, 439 high
    deg = back.configs_degrees()
    assert (deg[:, 0] < 90).all() and (deg[:, 2:] == 0).all()
    assert 0 <= back.images.min().item() and back.images.max().item() <= 1


# ----------------------------------------------------------------------------- bad input


def test_bad_folder_missing(tmp_path):
    with pytest.raises(BtfInputError, match="nowhere"):
        samplesets.read_sampleset(tmp_path / "nowhere")


def test_bad_folder_empty(tmp_path):
    (tmp_path / "readme.txt").write_text("x")
    with pytest.raises(BtfInputError, match="no samples"):
        samplesets.read_sampleset(tmp_path)


def test_bad_different_sizes(tmp_path):
    io.write_exr(tmp_path / "tl000_pl000_tv000_pv000.exr", torch.zeros(3, 4, 5))
    io.write_exr(tmp_path / "tl010_pl000_tv000_pv000.exr", torch.zeros(3, 4, 6))
    with pytest.raises(BtfInputError) as e:
        samplesets.read_sampleset(tmp_path)
    msg = str(e.value)
    assert "tl000_pl000_tv000_pv000.exr" in msg and "tl010_pl000_tv000_pv000.exr" in msg
    assert "6 x 4" in msg and "5 x 4" in msg


def test_bad_mixed_channels(tmp_path):
    io.write_exr(tmp_path / "tl000_pl000_tv000_pv000.exr", torch.zeros(3, 4, 5))
    io.write_exr(tmp_path / "tl010_pl000_tv000_pv000.exr", torch.zeros(1, 4, 5))
    with pytest.raises(BtfInputError, match="tl010_pl000_tv000_pv000.exr.*channel"):
        samplesets.read_sampleset(tmp_path)


@pytest.mark.parametrize("name", ["tl010_pl000_tv000.exr", "photo.exr", "tl010_pl000_tv000_pv000_tl020.exr"])
def test_bad_unparseable_name(tmp_path, name):
    io.write_exr(tmp_path / "tl000_pl000_tv000_pv000.exr", torch.zeros(3, 4, 5))
    io.write_exr(tmp_path / name, torch.zeros(3, 4, 5))
    with pytest.raises(BtfInputError, match=name.replace(".", r"\.")):
        samplesets.read_sampleset(tmp_path)


# 91: a light more than the calibration rounding (0.5 deg, clamped) below the horizon
@pytest.mark.parametrize("name", ["tl091_pl000_tv000_pv000.exr", "tl010_pl000_tv095_pv000.exr"])
def test_bad_theta_too_large(tmp_path, name):
    io.write_exr(tmp_path / name, torch.zeros(3, 4, 5))
    with pytest.raises(BtfInputError, match=f"{name}.*theta"):
        samplesets.read_sampleset(tmp_path)


def test_bad_theta_negative(tmp_path):
    io.write_exr(tmp_path / "a.exr", torch.zeros(3, 4, 5))
    manifest = {
        "format": MANIFEST_FORMAT,
        "color_space": "linear",
        "space": "rectified",
        "samples": [{"file": "a.exr", "theta_l": -5, "phi_l": 0, "theta_v": 0, "phi_v": 0}],
    }
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BtfInputError, match="a.exr.*theta"):
        samplesets.read_sampleset(tmp_path)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_bad_non_finite_pixels(tmp_path, bad):
    image = torch.zeros(3, 4, 5)
    image[1, 2, 3] = bad
    io.write_exr(tmp_path / "tl000_pl000_tv000_pv000.exr", image)
    with pytest.raises(BtfInputError, match="tl000_pl000_tv000_pv000.exr.*NaN"):
        samplesets.read_sampleset(tmp_path)


def test_bad_mask_size(tmp_path):
    io.write_exr(tmp_path / "tl000_pl000_tv000_pv000.exr", torch.zeros(3, 4, 5))
    io.write_image(tmp_path / "mask.png", torch.ones(1, 4, 6), srgb=False)
    with pytest.raises(BtfInputError) as e:
        samplesets.read_sampleset(tmp_path)
    assert "mask.png" in str(e.value) and "6 x 4" in str(e.value) and "5 x 4" in str(e.value)


def test_bad_mask_argument_missing(tmp_path):
    io.write_exr(tmp_path / "tl000_pl000_tv000_pv000.exr", torch.zeros(3, 4, 5))
    with pytest.raises(BtfInputError, match="nomask.png"):
        samplesets.read_sampleset(tmp_path, mask=tmp_path / "nomask.png")


def test_bad_lp_count(tmp_path):
    write_rti(tmp_path, [(0, 0, 1), (1, 0, 1)], count=3)
    with pytest.raises(BtfInputError, match=r"dirs\.lp.*3"):
        samplesets.read_sampleset(tmp_path)


def test_bad_lp_names_missing_file(tmp_path):
    write_rti(tmp_path, [(0, 0, 1), (1, 0, 1)])
    os.remove(tmp_path / "image01.png")
    with pytest.raises(BtfInputError, match=r"dirs\.lp.*image01\.png"):
        samplesets.read_sampleset(tmp_path)


def test_bad_lp_unlisted_image(tmp_path):
    write_rti(tmp_path, [(0, 0, 1), (1, 0, 1)])
    io.write_image(tmp_path / "extra.png", torch.zeros(3, 3, 4))
    with pytest.raises(BtfInputError, match=r"dirs\.lp.*extra\.png"):
        samplesets.read_sampleset(tmp_path)


def test_bad_lp_light_below_horizon(tmp_path):
    write_rti(tmp_path, [(0, 0, 1), (1, 0, -0.1)])
    with pytest.raises(BtfInputError, match=r"image01\.png.*theta"):
        samplesets.read_sampleset(tmp_path)


def test_bad_lp_two_files(tmp_path):
    write_rti(tmp_path, [(0, 0, 1)])
    (tmp_path / "other.lp").write_text("0\n")
    with pytest.raises(BtfInputError, match=r"other\.lp"):
        samplesets.read_sampleset(tmp_path)


def test_bad_lp_line(tmp_path):
    write_rti(tmp_path, [(0, 0, 1)])
    (tmp_path / "dirs.lp").write_text("1\nimage00.png 0.1 zero 1\n")
    with pytest.raises(BtfInputError, match=r"dirs\.lp, line 2"):
        samplesets.read_sampleset(tmp_path)


def test_bad_corrupt_image(tmp_path):
    io.write_exr(tmp_path / "tl000_pl000_tv000_pv000.exr", torch.zeros(3, 4, 5))
    (tmp_path / "tl010_pl000_tv000_pv000.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    with pytest.raises(BtfInputError, match=r"tl010_pl000_tv000_pv000\.png"):
        samplesets.read_sampleset(tmp_path)


def write_manifest(folder, **changes):
    io.write_exr(folder / "a.exr", torch.zeros(3, 4, 5))
    manifest = {
        "format": MANIFEST_FORMAT,
        "color_space": "linear",
        "space": "rectified",
        "samples": [{"file": "a.exr", "theta_l": 0, "phi_l": 0, "theta_v": 0, "phi_v": 0}],
    }
    manifest.update(changes)
    (folder / "manifest.json").write_text(json.dumps(manifest))


def test_bad_manifest_format(tmp_path):
    write_manifest(tmp_path, format="btftorch.sampleset/99")
    with pytest.raises(BtfInputError, match=r"manifest\.json.*'format'"):
        samplesets.read_sampleset(tmp_path)


@pytest.mark.parametrize("key", ["format", "color_space", "space", "samples"])
def test_bad_manifest_missing_key(tmp_path, key):
    write_manifest(tmp_path)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    del manifest[key]
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BtfInputError, match=rf"manifest\.json.*'{key}'"):
        samplesets.read_sampleset(tmp_path)


def test_bad_manifest_sample_key(tmp_path):
    write_manifest(tmp_path, samples=[{"file": "a.exr", "theta_l": 0, "phi_l": 0, "phi_v": 0}])
    with pytest.raises(BtfInputError, match=r"manifest\.json.*samples\[0\].*'theta_v'"):
        samplesets.read_sampleset(tmp_path)


def test_bad_manifest_value(tmp_path):
    write_manifest(tmp_path, samples=[{"file": "a.exr", "theta_l": "ten", "phi_l": 0, "theta_v": 0, "phi_v": 0}])
    with pytest.raises(BtfInputError, match=r"samples\[0\]\.theta_l"):
        samplesets.read_sampleset(tmp_path)


def test_bad_manifest_json(tmp_path):
    write_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text('{"format": ')
    with pytest.raises(BtfInputError, match=r"manifest\.json.*JSON"):
        samplesets.read_sampleset(tmp_path)


def test_bad_manifest_missing_file(tmp_path):
    write_manifest(tmp_path, samples=[{"file": "b.exr", "theta_l": 0, "phi_l": 0, "theta_v": 0, "phi_v": 0}])
    with pytest.raises(BtfInputError, match=r"b\.exr"):
        samplesets.read_sampleset(tmp_path)


def test_manifest_wins_over_names(tmp_path):
    io.write_exr(tmp_path / "tl010_pl020_tv030_pv040.exr", torch.zeros(3, 4, 5))
    write_manifest(
        tmp_path,
        samples=[{"file": "tl010_pl020_tv030_pv040.exr", "theta_l": 1, "phi_l": 2, "theta_v": 3, "phi_v": 4}],
    )
    back = samplesets.read_sampleset(tmp_path)
    assert back.configs_degrees()[0].tolist() == pytest.approx([1, 2, 3, 4])
    assert back.files == ["tl010_pl020_tv030_pv040.exr"]


def test_normal_maps_round_trip_in_exr_and_the_tangent_space_png(tmp_path):
    from btftorch.io import decode_normals, encode_normals, read_image, read_normal_map, write_normal_maps

    g = torch.Generator().manual_seed(3)
    normals = torch.randn(3, 9, 11, generator=g)
    normals[2] = normals[2].abs() + 0.1  # facing the viewer, as a height map's normals do
    normals = normals / normals.norm(dim=0, keepdim=True)
    write_normal_maps(tmp_path, normals)
    assert torch.equal(read_normal_map(tmp_path / "normals.exr"), normals / normals.norm(dim=0, keepdim=True))
    picture = read_image(tmp_path / "normals.png", srgb=False)
    # The usual encoding: a flat surface's normal (0, 0, 1) is (0.5, 0.5, 1.0), the lavender of normal maps.
    flat = encode_normals(torch.tensor([0.0, 0.0, 1.0]).reshape(3, 1, 1))
    assert flat.flatten().tolist() == [0.5, 0.5, 1.0]
    decoded, true = decode_normals(picture.double()), normals.double()
    # atan2 of |cross| and dot: acos near 1 would read float32's unit length as an angle
    angle = torch.rad2deg(torch.atan2(torch.linalg.cross(decoded, true, dim=0).norm(dim=0), (decoded * true).sum(0)))
    assert float(angle.max()) < 0.01  # 16 bits hold a normal to a hundredth of a degree
