"""BTF synthesis: references, warps, blending weights, and the methods on known answers."""

import dataclasses
import inspect
import math

import pytest
import torch

from btftorch import btfsynth, btfsynth_methods, config, configsets, datasets, references
from btftorch.blockcopy import to_gray
from btftorch.errors import BtfInputError
from btftorch.geometry import mirror_configs, rotate_configs
from btftorch.metrics import psnr
from btftorch.procedural import make_height
from btftorch.render import render


@pytest.fixture(scope="module")
def stones():
    return make_height("stones", (48, 48), seed=0)


def deg(*rows):
    return torch.deg2rad(torch.tensor(rows, dtype=torch.float64))


@pytest.mark.parametrize("quarter", [1, 2, 3])
def test_warp_matches_the_render_of_the_rotated_configuration(stones, quarter):
    config = deg([60, 20, 0, 0])
    sample = render(stones, torch.ones(1, 48, 48), config.float()).images
    r = torch.tensor([quarter * math.pi / 2])
    warped = references.warp_reference(sample, r, torch.tensor([False]))
    truth = render(torch.rot90(stones, quarter), torch.ones(1, 48, 48), rotate_configs(config, r).float()).images
    torch.testing.assert_close(warped, truth, atol=1e-5, rtol=0)


def test_warp_mirror_matches_the_render_of_the_mirrored_configuration(stones):
    config = deg([50, 70, 0, 0])
    sample = render(stones, torch.ones(1, 48, 48), config.float()).images
    warped = references.warp_reference(sample, torch.zeros(1), torch.tensor([True]))
    truth = render(stones.flip(0), torch.ones(1, 48, 48), mirror_configs(config).float()).images
    torch.testing.assert_close(warped, truth, atol=1e-5, rtol=0)


def test_a_rotated_periodic_sample_maps_back():
    bumps = make_height("bumps", (48, 48), seed=0)
    image = bumps[None, None] - bumps.min()
    r = torch.tensor([0.7])
    there = references.warp_reference(image, r, torch.tensor([False]))
    back = references.warp_reference(there, -r, torch.tensor([False]))
    # A rotated tile is no longer periodic: the way back is defined inside the inscribed disc.
    yy, xx = torch.meshgrid(torch.arange(48.0), torch.arange(48.0), indexing="ij")
    disc = (yy - 23.5) ** 2 + (xx - 23.5) ** 2 < 21.0**2
    err = (back - image)[0, 0][disc].abs()
    assert err.mean() < 0.05 * image.std()  # two bilinear resamplings only
    assert (there - image)[0, 0][disc].abs().mean() > 0.3 * image.std()


def test_references_find_a_rotated_copy_and_anisotropic_ones_do_not_rotate():
    samples = deg([30, 0, 0, 0], [60, 0, 0, 0], [60, 90, 20, 90])
    target = deg([60, 45, 0, 0])
    iso = references.reference_set(target, samples, k=1)
    assert iso.index.item() == 1 and iso.distance.item() < 1e-9
    assert math.isclose(iso.rotation.item(), math.radians(45), abs_tol=1e-9)
    aniso = references.reference_set(target, samples, k=2, isotropic=False)
    assert aniso.rotation.abs().max() == 0 and not aniso.mirrored.any()
    assert aniso.distance[0, 0] > 0.1


def test_blend_weights_change_continuously_as_references_enter_and_leave():
    samples = torch.deg2rad(
        torch.tensor([[t, p, 0.0, 0.0] for t in (15, 35, 55, 75) for p in (0, 120, 240)], dtype=torch.float64)
    )
    path = torch.deg2rad(
        torch.stack(
            [torch.linspace(10, 80, 400), torch.linspace(0, 200, 400), torch.zeros(400), torch.zeros(400)], 1
        ).double()
    )
    refs = references.reference_set(path, samples, k=3, isotropic=False)
    dense = torch.zeros(400, len(samples), dtype=torch.float64).scatter_(1, refs.index, refs.weight)
    torch.testing.assert_close(dense.sum(1), torch.ones(400, dtype=torch.float64))
    assert len(torch.unique(refs.index[:, 0])) > 3  # the nearest sample did change along the path
    # Continuity: around the largest step-to-step change, finer steps give proportionally
    # smaller changes (a jump would stay whatever the step).
    i = int((dense[1:] - dense[:-1]).abs().amax(1).argmax())
    t = torch.linspace(0, 1, 1001, dtype=torch.float64)[:, None]
    fine = path[i] + t * (path[i + 1] - path[i])
    refs = references.reference_set(fine, samples, k=3, isotropic=False)
    dense = torch.zeros(1001, len(samples), dtype=torch.float64).scatter_(1, refs.index, refs.weight)
    assert (dense[1:] - dense[:-1]).abs().max() < 0.01


def test_bad_requests_are_clear_errors(stones):
    images = torch.zeros(2, 3, 48, 48)
    configs = deg([30, 0, 0, 0], [60, 0, 0, 0])
    with pytest.raises(BtfInputError, match="btfsynth.configs"):
        btfsynth_methods.synthesize_btf(torch.zeros(0, 4), images, configs, height=stones)
    with pytest.raises(BtfInputError, match="same size"):
        btfsynth_methods.synthesize_btf(deg([40, 0, 0, 0]), images, configs, height=stones[:40])
    with pytest.raises(BtfInputError, match="btfsynth.method"):
        btfsynth_methods.synthesize_btf(deg([40, 0, 0, 0]), images, configs, height=stones, method="magic")


def test_sparse_samples_still_give_output_and_warn(stones):
    configs = deg([20, 0, 0, 0], [25, 90, 0, 0])
    images = render(stones, torch.ones(3, 48, 48), configs.float()).images
    out, _, warnings = btfsynth_methods.synthesize_btf(
        deg([80, 0, 0, 0]), images, configs, height=stones, method="nearest", max_distance=0.3
    )
    assert out.shape == (1, 3, 48, 48) and torch.isfinite(out).all()
    assert warnings and "too sparse" in warnings[0]


def test_blockcopy_reproduces_a_sample_at_its_own_configuration(stones):
    configs = deg([30, 0, 0, 0], [60, 45, 0, 0], [45, 200, 0, 0])
    albedo = torch.full((3, 48, 48), 0.5)
    images = render(stones, albedo, configs.float()).images
    out, refs, _ = btfsynth_methods.synthesize_btf(configs[1:2], images, configs, height=stones, k=2)
    assert refs.weight[0, 0] == 1
    torch.testing.assert_close(out[0], images[1])


def test_blockcopy_beats_the_nearest_sample_on_a_held_out_light(stones):
    albedo = torch.full((3, 48, 48), 0.5)
    configs = torch.deg2rad(
        torch.tensor([[t, p, 0.0, 0.0] for t in (20, 50, 70) for p in (0, 90, 180, 270)], dtype=torch.float64)
    )
    images = render(stones, albedo, configs.float()).images
    target = deg([62, 130, 0, 0])
    truth = render(stones, albedo, target.float()).images
    # Blocks scaled to the 48 x 48 test image (the defaults suit 128 and larger).
    copied, _, _ = btfsynth_methods.synthesize_btf(
        target, images, configs, height=stones, k=1, isotropic=False, block_sizes=(4, 2, 1)
    )
    nearest, _, _ = btfsynth_methods.synthesize_btf(target, images, configs, method="nearest", isotropic=False)
    assert psnr(copied, truth) > psnr(nearest, truth) + 3


def test_bad_modes_and_rotation_of_anisotropic_samples_are_clear_errors(stones):
    images = torch.zeros(2, 3, 48, 48)
    configs = deg([30, 0, 0, 0], [60, 0, 0, 0])
    with pytest.raises(BtfInputError, match="anisotropic"):
        btfsynth_methods.synthesize_btf(
            deg([40, 0, 0, 0]), images, configs, height=stones, isotropic=False, rotate=True
        )
    with pytest.raises(BtfInputError, match="anisotropic"):
        btfsynth_methods.synthesize_btf(
            deg([40, 0, 0, 0]), images, configs, height=stones, isotropic=False, economy=True
        )
    with pytest.raises(BtfInputError, match="new one"):
        btfsynth_methods.synthesize_btf(deg([40, 0, 0, 0]), images, configs, method="blend", mode="synthesize")


def _bump(n=32):
    """A round bump centred on the image centre: symmetric under quarter turns and mirrors."""
    r = torch.arange(n, dtype=torch.float32) - (n - 1) / 2
    return 4.0 * torch.exp(-(r[:, None] ** 2 + r[None] ** 2) / 40.0)


def test_isotropic_economy_rotates_one_image_per_class_exactly_on_a_symmetric_surface():
    height, albedo = _bump(), torch.full((3, 32, 32), 0.6)
    targets = deg(
        *[[50, 30 + q, 40, q] for q in (0, 90, 180, 270)],
        *[[50, q - 30, 40, q] for q in (0, 90)],
        [35, 0, 0, 0],
        [35, 90, 0, 0],
    )
    assert len(references.canonical_configs(targets)[0]) == 2
    direct, _, _ = btfsynth_methods.synthesize_btf(
        targets, albedo[None], deg([0, 0, 0, 0]), height=height, albedo=albedo, method="render", k=1
    )
    economy, _, _ = btfsynth_methods.synthesize_btf(
        targets, albedo[None], deg([0, 0, 0, 0]), height=height, albedo=albedo, method="render", k=1, economy=True
    )
    torch.testing.assert_close(economy, direct, atol=2e-4, rtol=0)


def test_written_batches_equal_the_returned_images(stones):
    configs = deg([30, 0, 0, 0], [60, 45, 0, 0], [45, 200, 20, 90])
    albedo = torch.full((3, 48, 48), 0.5)
    images = render(stones, albedo, configs.float()).images
    targets = deg([40, 10, 0, 0], [55, 100, 10, 30], [20, 300, 30, 200])
    kept, _, _ = btfsynth_methods.synthesize_btf(
        targets, images, configs, height=stones, albedo=albedo, block_sizes=(8, 4), batch=2
    )
    written = torch.zeros_like(kept)
    out, _, _ = btfsynth_methods.synthesize_btf(
        targets,
        images,
        configs,
        height=stones,
        albedo=albedo,
        block_sizes=(8, 4),
        batch=2,
        write=lambda i, x: written.index_copy_(0, i, x),
    )
    assert out.numel() == 0
    torch.testing.assert_close(written, kept)


def test_template_shading_gives_the_template_gray_and_keeps_the_copy_colour():
    copied = torch.rand(3, 8, 8, generator=torch.Generator().manual_seed(0)) + 0.1
    template = torch.rand(1, 8, 8, generator=torch.Generator().manual_seed(1))
    out = btfsynth_methods.shade_by_template(copied, template)
    torch.testing.assert_close(to_gray(out), template)
    torch.testing.assert_close(out / out.sum(0), copied / copied.sum(0))


def test_auto_prefers_the_render_when_it_explains_the_samples_and_the_samples_when_it_does_not(stones):
    albedo = torch.full((3, 48, 48), 0.5)
    configs = torch.deg2rad(
        torch.tensor([[t, p, 0.0, 0.0] for t in (20, 45, 65) for p in (0, 120, 240)], dtype=torch.float64)
    )
    images = render(stones, albedo, configs.float()).images
    keep, held = configsets.holdout_split(configs, 3)
    options = dict(k=2, isotropic=False, block_sizes=(8, 4))
    right, scores = btfsynth.select_method(
        images[keep], configs[keep], images[held], configs[held], height=stones, albedo=albedo, **options
    )
    # Exact height and albedo: the render, and blocks shaded by its template, are exact.
    assert right[1] == "template" and scores["render/template"] > 60 and scores["blend/template"] < 40
    # A flat height map cannot explain shadows and shading: with dense samples, the samples win
    # (copied, blended, or kriged over the flat render: every pixel registers exactly there).
    dense = torch.deg2rad(
        torch.tensor([[t, p, 0.0, 0.0] for t in (30, 35, 40) for p in range(0, 360, 20)], dtype=torch.float64)
    )
    images = render(stones, albedo, dense.float()).images
    keep, held = configsets.holdout_split(dense, 3)
    wrong, scores = btfsynth.select_method(
        images[keep], dense[keep], images[held], dense[held], height=torch.zeros(48, 48), albedo=albedo, **options
    )
    assert wrong[1] == "reference" or wrong[0] in ("blend", "residual")
    assert scores["render/template"] < max(scores.values()) - 3
    with pytest.raises(BtfInputError, match="holdout"):
        configsets.holdout_split(dense, 0)


#: The btfsynth settings the stage itself reads (which images, which method, how to choose and
#: where to write): every other one is a keyword of synthesize_btf, passed by synthesis_options.
STAGE_SETTINGS = {
    "configs",
    "mode",
    "method",
    "shading",
    "holdout",
    "select_crop",
    "shard",
    "num_shards",
    "previews",
    "half",
}


def test_every_btfsynth_setting_reaches_synthesize():
    bc = config.BtfsynthConfig(
        k=5, rotate=False, economy=True, block_sizes=[8], search_radius=None, align="none", max_distance=0.25, batch=2
    )
    options = btfsynth.synthesis_options(bc)
    settings = {f.name for f in dataclasses.fields(config.BtfsynthConfig)}
    assert set(options) == settings - STAGE_SETTINGS  # a new setting is passed on, or named a stage's
    assert set(options) <= set(inspect.signature(btfsynth_methods.synthesize_btf).parameters)
    assert options == {
        "k": 5,
        "rotate": False,
        "economy": True,
        "block_sizes": (8,),
        "search_radius": None,
        "align": "none",
        "max_distance": 0.25,
        "batch": 2,
    }


def test_targets_are_the_shard_of_the_wanted_configurations():
    whole, spec = btfsynth.targets(config.BtfsynthConfig(), "ubo81:400")
    parts = [btfsynth.targets(config.BtfsynthConfig(shard=i, num_shards=3), "ubo81:400")[0] for i in range(3)]
    assert spec == "ubo81:400" and sum(map(len, parts)) == len(whole)
    assert torch.equal(parts[1], whole[1::3])


def test_the_score_read_from_the_truth_folder_is_the_score_in_memory(tmp_path, monkeypatch):
    from btftorch.io import write_exr  # noqa: PLC0415
    from btftorch.metrics import ssim_map  # noqa: PLC0415
    from btftorch.samplesets import sample_names  # noqa: PLC0415

    g = torch.Generator().manual_seed(0)
    configs = torch.deg2rad(torch.tensor([[10.0 * i, 5.0 * i, 20.0, 30.0] for i in range(7)], dtype=torch.float64))
    truth, made = torch.rand(2, 7, 3, 16, 16, generator=g) * 1.2
    shadow = torch.rand(7, 16, 16, generator=g) < 0.3
    names = sample_names(configs, "exr")
    for folder, images in (("btf", made), ("truth", truth)):
        for name, image in zip(names, images):
            write_exr(tmp_path / folder / name, image)
    outputs = btfsynth.BtfsynthOutputs(names, configs, "reconstruct", "render", "template", {}, (3, 16, 16), {})
    monkeypatch.setattr(btfsynth, "SCORE_CHUNK", 3)  # chunks of 3, the last short
    got = btfsynth.score(tmp_path / "btf", outputs, datasets.TruthBtf(tmp_path / "truth", names, configs), shadow)
    a, b = made.clamp(0, 1), truth.clamp(0, 1)
    error, similarity = (a - b).double().square(), ssim_map(a, b).double()
    dark = shadow[:, None].expand_as(error)
    want = {
        "psnr_db": 10 * math.log10(1 / float(error.mean())),
        "ssim": float(similarity.mean()),
        "shadow_share": float(dark.double().mean()),
        "psnr_shadow_db": 10 * math.log10(1 / float(error[dark].mean())),
        "ssim_shadow": float(similarity[dark].mean()),
    }
    assert got.keys() == want.keys()
    assert all(got[k] == pytest.approx(want[k], rel=1e-9) for k in want)


def test_auto_leaves_its_default_only_for_a_clear_winner(stones):
    """A flat height explains no shading, so its render (the default here) loses clearly to the
    dense samples' copies over several held-out images; over one image nothing is clear."""
    albedo = torch.full((3, 48, 48), 0.5)
    dense = torch.deg2rad(
        torch.tensor([[t, p, 0.0, 0.0] for t in (30, 35, 40) for p in range(0, 360, 20)], dtype=torch.float64)
    )
    images = render(stones, albedo, dense.float()).images
    options = dict(k=2, isotropic=False, block_sizes=(8, 4), height=torch.zeros(48, 48), albedo=albedo)
    render_default = ("render", "template")
    for count, kept in ((3, False), (1, True)):
        keep, held = configsets.holdout_split(dense, count)
        choice, scores = btfsynth.select_method(
            images[keep], dense[keep], images[held], dense[held], default=render_default, **options
        )
        assert scores["render/template"] < max(scores.values()) - 3
        assert (choice == render_default) == kept
