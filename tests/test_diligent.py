"""The DiLiGenT layout, read as that benchmark publishes it: image list, light directions and
RGB intensities (each image divided by its own), the object mask, linear PNG values and the
ground-truth normals; and on the development copies, when present, the benchmark's own
least-squares figure, which only the right frame reproduces."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from btftorch import io, samplesets
from btftorch.metrics import angular_error
from btftorch.photometric import photometric_stereo

DILIGENT = Path(os.environ.get("BTFTORCH_DATA", "data")) / "diligent"


def _write_folder(folder: Path, *, intensities: bool = True) -> dict:
    folder.mkdir()
    g = torch.Generator().manual_seed(0)
    lights = torch.tensor([[0.3, 0.2, 0.93], [-0.4, 0.1, 0.91], [0.0, -0.5, 0.87], [0.2, 0.6, 0.77]])
    lights = lights / lights.norm(dim=1, keepdim=True)
    gains = torch.tensor([[1.2, 1.5, 2.0], [0.9, 1.0, 1.1], [1.4, 1.3, 1.2], [2.0, 1.8, 1.6]])
    stored = torch.rand(4, 3, 6, 7, generator=g) * 0.9
    names = [f"{i + 1:03d}.png" for i in range(4)]
    for name, image in zip(names, stored):
        io.write_image(folder / name, image, bits=16, srgb=False)  # linear values, as published
    (folder / samplesets.DILIGENT_NAMES).write_text("\n".join(names) + "\n")
    (folder / samplesets.DILIGENT_LIGHTS).write_text(
        "\n".join(" ".join(f"{v:.6f}" for v in row) for row in lights.tolist())
    )
    if intensities:
        (folder / samplesets.DILIGENT_INTENSITIES).write_text(
            "\n".join(" ".join(map(str, row)) for row in gains.tolist())
        )
    mask = torch.zeros(3, 6, 7)
    mask[:, 1:5, 2:6] = 1.0
    io.write_image(folder / "mask.png", mask, bits=8, srgb=False)
    normals = torch.zeros(3, 6, 7)
    normals[2, 1:5, 2:6] = 2.0  # not unit on disk: the reader normalises
    io.write_exr(folder / samplesets.DILIGENT_NORMALS, normals)
    (folder / "Normal_gt.png").write_bytes((folder / "mask.png").read_bytes())  # not a sample
    stored = torch.round(stored * 65535) / 65535  # what 16 bits hold
    return {"lights": lights, "gains": gains, "stored": stored, "mask": mask[0] > 0}


def test_the_layout_is_read_with_intensities_divided_frame_and_mask(tmp_path):
    truth = _write_folder(tmp_path / "obj")
    assert samplesets.is_diligent(tmp_path / "obj")
    samples = samplesets.read_sampleset(tmp_path / "obj")
    assert len(samples) == 4 and samples.light_intensity is None  # unit white light once divided
    expected = truth["stored"] / truth["gains"][:, :, None, None]
    torch.testing.assert_close(samples.images, expected, atol=1e-6, rtol=1e-5)
    theta, phi = samples.configs[:, 0], samples.configs[:, 1]
    back = torch.stack((torch.sin(theta) * torch.cos(phi), torch.sin(theta) * torch.sin(phi), torch.cos(theta)), 1)
    torch.testing.assert_close(back.float(), truth["lights"], atol=1e-5, rtol=0)  # x right, y up, z to the camera
    assert (samples.configs[:, 2:] == 0).all()
    assert torch.equal(samples.mask, truth["mask"])
    normals = io.read_normal_map(tmp_path / "obj" / samplesets.DILIGENT_NORMALS)
    assert torch.equal(normals[2][truth["mask"]], torch.ones(16)) and (normals[:, ~truth["mask"]] == 0).all()
    # every file of the layout counts as an input of the run (its digest)
    listed = {p.name for p in samplesets.sampleset_files(tmp_path / "obj")}
    assert set(samplesets.DILIGENT_FILES) <= listed


def test_without_intensities_the_images_are_kept_and_bad_tables_are_refused(tmp_path):
    truth = _write_folder(tmp_path / "obj", intensities=False)
    torch.testing.assert_close(samplesets.read_sampleset(tmp_path / "obj").images, truth["stored"], atol=1e-6, rtol=0)
    (tmp_path / "obj" / samplesets.DILIGENT_LIGHTS).write_text("0 0 1\n0.1 0.2\n0 0 1\n0 0 1\n")
    with pytest.raises(io.BtfInputError, match=r"light_directions.txt, line 2: expected 3 numbers"):
        samplesets.read_sampleset(tmp_path / "obj")
    (tmp_path / "obj" / samplesets.DILIGENT_LIGHTS).write_text("0 0 1\n0 0 1\n")
    with pytest.raises(io.BtfInputError, match="has 2 rows but filenames.txt lists 4 images"):
        samplesets.read_sampleset(tmp_path / "obj")


@pytest.mark.skipif(not (DILIGENT / "pot2").is_dir(), reason="DiLiGenT development copies absent")
def test_least_squares_on_all_96_lights_reproduces_the_benchmark_figure_on_pot2():
    samples = samplesets.read_sampleset(DILIGENT / "pot2")
    truth = io.read_normal_map(DILIGENT / "pot2" / samplesets.DILIGENT_NORMALS)
    lights = torch.stack(
        (
            torch.sin(samples.configs[:, 0]) * torch.cos(samples.configs[:, 1]),
            torch.sin(samples.configs[:, 0]) * torch.sin(samples.configs[:, 1]),
            torch.cos(samples.configs[:, 0]),
        ),
        1,
    ).float()
    normals, _ = photometric_stereo(samples.images, lights)
    error = float(angular_error(normals, truth, samples.mask).mean())
    # Published 14.65 deg on the 16-bit originals, about a degree more on these 8-bit crops; a
    # flipped y or a missed intensity division is tens of degrees off.
    assert len(samples) == 96 and 14.0 < error < 17.0, error
    # A few mask texels on the silhouette have no measured normal (zero in the file).
    measured = truth[:, samples.mask].norm(dim=0)
    assert (measured > 0).float().mean() > 0.99 and torch.allclose(measured[measured > 0], torch.tensor(1.0))
