"""Height from shading and its baseline: known-answer cases."""

import math

import pytest
import torch

from btftorch import hfs, hfs_model, hfs_solver, integration, photometric
from btftorch.brdf import Brdf
from btftorch.config import SolverConfig
from btftorch.errors import BtfInputError
from btftorch.geometry import config_directions
from btftorch.metrics import height_rmse, normal_error_stats, normals_from_height
from btftorch.render import render
from btftorch.samplesets import SampleSet


def configs(*lights):
    """Fixed-view configurations (radians) from (theta_l, phi_l) pairs in degrees."""
    rows = [[t, p, 0.0, 0.0] for t, p in lights]
    return torch.deg2rad(torch.tensor(rows, dtype=torch.float64)).float()


EIGHT = configs((30, 0), (30, 90), (30, 180), (30, 270), (50, 45), (50, 135), (50, 225), (50, 315))


def sinusoid(h=32, w=32, amplitude=1.0, period=16):
    x = torch.arange(w, dtype=torch.float32)
    y = torch.arange(h, dtype=torch.float32)
    return amplitude * (torch.sin(2 * math.pi * x / period)[None] + torch.cos(2 * math.pi * y / period)[:, None])


def test_baseline_recovers_a_sinusoid_and_its_albedo():
    height = sinusoid()
    albedo = torch.full((3, 32, 32), 0.5)
    albedo[1] = 0.7
    images = render(height, albedo, EIGHT, shadows=False).images
    z, rho = photometric.baseline(images, EIGHT)
    assert normal_error_stats(normals_from_height(z), normals_from_height(height))["normal_mean_deg"] < 0.1
    assert height_rmse(z, height) < 1e-3
    torch.testing.assert_close(rho, albedo, atol=1e-3, rtol=0)


def test_integration_inverts_the_renderers_normals():
    height = sinusoid(24, 40, amplitude=2.0, period=8)
    height = height - height.mean()
    torch.testing.assert_close(integration.integrate_normals(normals_from_height(height)), height, atol=1e-4, rtol=0)


def test_plane_is_recovered_flat_from_a_flat_start():
    images = render(torch.zeros(16, 16), torch.full((1, 16, 16), 0.6), EIGHT).images
    res = hfs_solver.solve(images, EIGHT, opts=hfs.HfsOptions(init="flat"))
    assert res.height.abs().max() < 1e-3
    torch.testing.assert_close(res.albedo, torch.full((1, 16, 16), 0.6), atol=1e-3, rtol=0)


def test_solve_keeps_a_sinusoid_and_energy_never_rises_within_a_stage():
    height = sinusoid()
    images = render(height, torch.full((1, 32, 32), 0.5), EIGHT).images
    res = hfs_solver.solve(images, EIGHT)
    err = normal_error_stats(normals_from_height(res.height), normals_from_height(height))
    assert err["normal_mean_deg"] < 1.0
    assert torch.isfinite(res.height).all() and torch.isfinite(res.albedo).all()
    stages = {}
    for row in res.energy:
        stages.setdefault((row["level"], row["stage"]), []).append(row["energy"])
    assert stages
    for values in stages.values():
        assert all(b <= a + 1e-12 for a, b in zip(values, values[1:]))


def test_classification_marks_the_cast_shadow_of_a_box():
    height = torch.zeros(32, 48)
    height[12:20, 20:28] = 5.0
    albedo = torch.full((1, 32, 48), 0.5)
    grazing = configs((60, 0), (30, 90), (30, 200), (40, 300))
    images = render(height, albedo, grazing).images
    lights = photometric.light_matrix(grazing)
    classes, weights = hfs_model.classify(images, torch.ones(4, 1), lights, height, albedo, hfs.HfsOptions(), grazing)
    cast = render(height, albedo, grazing).shadow
    assert cast[0].sum() > 20
    assert (classes[cast] == hfs_model.SHADOW).all()
    assert (weights[cast] == hfs.HfsOptions().shadow_weight).all()
    lit_flat = ~cast[0] & (height == 0) & (torch.arange(48)[None] < 12)
    assert (classes[0][lit_flat] == hfs_model.NORMAL).all()


def test_too_few_or_coplanar_lights_fail_clearly():
    images = torch.rand(2, 1, 8, 8)
    with pytest.raises(BtfInputError, match="at least 3 lights"):
        hfs_solver.solve(images, configs((30, 0), (40, 90)))
    coplanar = configs((30, 0), (50, 0), (60, 180), (20, 180))
    images = torch.rand(4, 1, 8, 8)
    with pytest.raises(BtfInputError, match="coplanar"):
        photometric.baseline(images, coplanar)
    res = hfs_solver.solve(images, coplanar)
    assert any("coplanar" in w for w in res.warnings)
    assert torch.isfinite(res.height).all()


def test_trimmed_least_squares_ignores_cast_shadows_that_bias_the_baseline():
    height = torch.zeros(32, 48)
    height[12:20, 20:28] = 4.0
    albedo = torch.full((1, 32, 48), 0.5)
    grazing = configs((70, 0), (70, 90), (70, 180), (70, 270), (30, 45), (30, 135), (30, 225), (30, 315))
    images = render(height, albedo, grazing).images
    lights = photometric.light_matrix(grazing)
    truth = normals_from_height(height)
    plain, _ = photometric.photometric_stereo(images, lights)
    trimmed, _ = photometric.photometric_stereo(images, lights, drop_dark=0.25, drop_bright=0.25)
    plain_err = normal_error_stats(plain, truth)["normal_mean_deg"]
    trimmed_err = normal_error_stats(trimmed, truth)["normal_mean_deg"]
    assert plain_err > 1.0
    assert trimmed_err < 0.3 * plain_err
    res = hfs_solver.solve(images, grazing, opts=hfs.HfsOptions(init="robust", max_iter=10))
    assert torch.isfinite(res.height).all()


def test_fit_lobe_recovers_the_renderers_glossy_lobe_and_refuses_one_on_lambert():
    height = sinusoid(amplitude=1.5)
    albedo = torch.full((3, 32, 32), 0.4)
    lights, views = photometric.light_matrix(EIGHT), config_directions(EIGHT.double())[1].float()
    everything = torch.ones(8, 32, 32)
    glossy = render(height, albedo, EIGHT, brdf=Brdf(specular=0.3, roughness=0.25), shadows=False).images
    lobe = hfs_model.fit_lobe(glossy, torch.ones(8, 3), lights, views, height, everything)
    assert lobe.roughness == pytest.approx(0.25, rel=0.15)
    assert lobe.specular == pytest.approx(0.3, rel=0.1)
    matte = render(height, albedo, EIGHT, shadows=False).images
    assert hfs_model.fit_lobe(matte, torch.ones(8, 3), lights, views, height, everything).specular == 0


# Views and lights up to 70 deg: a clear coat's Fresnel shows at grazing angles.
GRAZING = torch.deg2rad(
    torch.tensor(
        [
            (t_l, p, t_v, (p + 150 + 40 * i) % 360)
            for i, (t_l, p, t_v) in enumerate(
                [
                    (20, 0, 60),
                    (40, 60, 10),
                    (60, 120, 45),
                    (70, 180, 30),
                    (30, 240, 70),
                    (50, 300, 20),
                    (65, 30, 55),
                    (45, 210, 65),
                    (25, 90, 35),
                    (55, 270, 0),
                ]
            )
        ],
        dtype=torch.float64,
    )
).float()


def _glossy(height, coating):
    brdf = Brdf(specular=0.3, roughness=0.25, coating=coating)
    return render(height, torch.full((3, *height.shape), 0.4), GRAZING, brdf=brdf, shadows=False).images


def test_fit_coat_finds_the_renderers_clear_coat_and_refuses_one_on_uncoated_images():
    height = sinusoid(amplitude=1.5)
    albedo = torch.full((3, 32, 32), 0.4)
    lights, views = photometric.light_matrix(GRAZING), config_directions(GRAZING.double())[1].float()
    hits = hfs_solver._hit_grid(height, GRAZING)
    everything, e = torch.ones(len(GRAZING), 32, 32), torch.ones(len(GRAZING), 3)
    coated = _glossy(height, 1.49)
    lobe, fitted = hfs_model.fit_coat(coated, e, lights, views, height, everything, everything, hits, albedo, 0.0)
    assert lobe.coating == hfs_model.COATING_IOR
    assert lobe.specular == pytest.approx(0.3, rel=0.1)
    assert lobe.roughness == pytest.approx(0.25, rel=0.15)
    assert fitted.mean().item() == pytest.approx(0.4, rel=0.02)
    bare = _glossy(height, 0.0)
    assert hfs_model.fit_coat(bare, e, lights, views, height, everything, everything, hits, albedo, 0.0) is None


def test_solve_models_the_coat_it_finds_and_recovers_the_height_under_it():
    height = sinusoid(amplitude=1.5)
    truth = normals_from_height(height)
    coated = hfs_solver.solve(_glossy(height, 1.49), GRAZING)
    assert coated.brdf.coating == hfs_model.COATING_IOR
    # Measured 0.18 deg; the uncoated model's solve of the same images 1.62 deg.
    assert normal_error_stats(normals_from_height(coated.height), truth)["normal_mean_deg"] < 0.5
    assert hfs_solver.solve(_glossy(height, 0.0), GRAZING).brdf.coating == 0


def test_a_coat_given_to_the_solve_is_taken_not_chosen():
    height = sinusoid(amplitude=1.5)
    images = _glossy(height, 1.49)
    # The bounce's second solve takes the first's choice: one solve, the height as good.
    given = hfs_solver.solve(images, GRAZING, coating=hfs_model.COATING_IOR)
    assert given.brdf.coating == hfs_model.COATING_IOR
    error = normal_error_stats(normals_from_height(given.height), normals_from_height(height))["normal_mean_deg"]
    assert error < 0.5
    assert hfs_solver.solve(images, GRAZING, coating=0.0).brdf.coating == 0  # no coat: none chosen


def test_a_start_given_to_the_solve_is_the_only_one_solved_and_gives_that_starts_height(monkeypatch):
    height = sinusoid(amplitude=1.5)
    images = render(height, torch.full((3, 32, 32), 0.4), EIGHT, brdf=Brdf(specular=0.3, roughness=0.25)).images
    solved = {}
    solve_from = hfs_solver._solve_from

    def recording(start, *args, **kwargs):
        out = solve_from(start, *args, **kwargs)
        solved[start] = out[0]
        return out

    monkeypatch.setattr(hfs_solver, "_solve_from", recording)
    chosen = hfs_solver.solve(images, EIGHT)
    # A glossy lobe is found, so the flat start (on its own pyramid) is tried beside the baseline.
    assert set(solved) == {"baseline", "flat"} and chosen.start in solved
    assert torch.equal(chosen.height, solved[chosen.start] - solved[chosen.start].mean())
    tried = dict(solved)
    for start in ("baseline", "flat"):
        solved.clear()
        given = hfs_solver.solve(images, EIGHT, start=start)
        # One solve, the same as that start's in the choice above (the flat one on its pyramid).
        assert list(solved) == [start] and given.start == start
        assert torch.equal(given.height, tried[start] - tried[start].mean())


def test_solve_with_the_lobe_beats_the_lambertian_model_on_glossy_images():
    height = sinusoid(amplitude=1.5)
    images = render(height, torch.full((3, 32, 32), 0.4), EIGHT, brdf=Brdf(specular=0.3, roughness=0.25)).images
    truth = normals_from_height(height)
    errors = {}
    for specular in ("fit", "off"):
        res = hfs_solver.solve(images, EIGHT, opts=hfs.HfsOptions(specular=specular))
        errors[specular] = normal_error_stats(normals_from_height(res.height), truth)["normal_mean_deg"]
        if specular == "fit":
            assert res.brdf.specular > 0.1
        else:
            assert res.brdf.specular == 0
    assert errors["fit"] < 0.7 * errors["off"]


# ----------------------------------------------------------------------------- real sizes (issue 20)


def test_fine_levels_apply_only_above_the_threshold():
    assert hfs_solver._fine_levels(1024, 1024, hfs.HfsOptions()) == 0  # off by default
    opts = hfs.HfsOptions(fine_schedule_above_texels=256)
    assert [hfs_solver._fine_levels(n, n, opts) for n in (128, 256, 512, 1024)] == [0, 0, 2, 3]
    assert hfs_solver._fine_levels(512, 384, opts) == 2  # down to 128 x 96
    assert hfs_solver._fine_levels(514, 514, opts) == 1  # 257 does not halve
    assert hfs_solver._fine_levels(1024, 1024, hfs.HfsOptions(fine_schedule_above_texels=0)) == 0
    assert (
        hfs_solver._fine_levels(1024, 1024, hfs.HfsOptions(fine_schedule_above_texels=256, full_schedule_texels=256))
        == 2
    )


@pytest.mark.parametrize("oblique", [False, True])
@pytest.mark.parametrize("glossy", [False, True])
def test_the_data_term_from_moments_equals_autograds(glossy, oblique):
    """Value, gradient and albedo of the data term from per-stage sums (hfs_model._ShadedData)
    against autograd through the direct residual."""
    torch.manual_seed(0)
    k, n = 6, 12
    theta_v = torch.rand(k) * 0.8 if oblique else torch.zeros(k)
    cfg = torch.stack([torch.rand(k), torch.rand(k) * 6.28, theta_v, torch.rand(k) * 6.28], 1)
    lights = photometric.light_matrix(cfg).double()
    lobe = hfs_model.Lobe(0.3, 0.25, config_directions(cfg.double())[1]) if glossy else None
    images, e = torch.rand(k, 3, n, n, dtype=torch.float64), torch.rand(k, 3, dtype=torch.float64) + 0.5
    weights, prior = torch.rand(k, n, n, dtype=torch.float64), torch.rand(3, n, n, dtype=torch.float64)
    z0 = torch.randn(n, n, dtype=torch.float64)
    hits = hfs_solver._hit_grid(z0.float(), cfg)
    assert (hits is None) != oblique
    hits = None if hits is None else hits.double()
    out = []
    for moments in (None, hfs_model.data_moments(images, e, weights, prior, 0.05)):
        z = z0.clone().requires_grad_(True)
        data, smooth, albedo = hfs_model.energy_terms(
            z, images, e, lights, weights, prior, 0.05, torch.ones(n, n), 0.01, hits, lobe, moments=moments
        )
        (data + smooth).backward()
        out.append((data.detach(), z.grad, albedo))
    for a, b in zip(*out):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-12)


def test_the_data_term_from_moments_keeps_float32_precision():
    """float32 inputs: the moments cancel in float64, so the value stays within float32
    rounding of a float64 evaluation, though the data term is a small difference of large sums
    (images explained to 1e-3). The gradient is summed in float32 from terms of the images'
    size to a residual's: within a few times the rounding of autograd's through the residual
    (measured 3.8x) and 1e-3 of its largest component."""
    torch.manual_seed(1)
    k, n = 8, 16
    cfg = torch.stack([torch.rand(k) + 0.2, torch.rand(k) * 6.28, torch.zeros(k), torch.zeros(k)], 1)
    lights = photometric.light_matrix(cfg).double()
    z0 = torch.randn(n, n, dtype=torch.float64) * 0.3
    shade = hfs_model.shading(z0, lights, None)[0]
    images = 0.6 * shade[:, None].expand(-1, 3, -1, -1) + 1e-3 * torch.randn(k, 3, n, n, dtype=torch.float64)
    args = (torch.ones(k, 3), torch.ones(k, n, n), torch.full((3, n, n), 0.6), 1e-3)

    def evaluate(dtype, moments):
        z = z0.to(dtype).clone().requires_grad_(True)
        im, e, weights, prior = (x.to(dtype) for x in (images, *args[:3]))
        m = hfs_model.data_moments(im, e, weights, prior, args[3]) if moments else None
        data = hfs_model.energy_terms(
            z, im, e, lights.to(dtype), weights, prior, args[3], torch.ones(n, n), 0.0, moments=m
        )[0]
        data.backward()
        return data.double().detach(), z.grad.double()

    v64, g64 = evaluate(torch.float64, True)
    v32, g32 = evaluate(torch.float32, True)
    direct32 = evaluate(torch.float32, False)[1]
    assert abs(v32 - v64) < 1e-5 * v64
    assert (g32 - g64).abs().max() < min(5 * (direct32 - g64).abs().max(), 1e-3 * g64.abs().max())


def _large(size=64, specular=0.0):
    height = sinusoid(size, size, amplitude=1.5, period=size // 2)
    brdf = Brdf(specular=specular, roughness=0.25)
    return height, render(height, torch.full((3, size, size), 0.4), EIGHT, brdf=brdf).images


def test_small_images_are_solved_as_before():
    height, images = _large(32)
    opts = hfs.HfsOptions(max_iter=5, fine_schedule_above_texels=32, full_schedule_texels=16)
    new = hfs_solver.solve(images, EIGHT, opts=opts)
    old = hfs_solver.solve(images, EIGHT, opts=hfs.HfsOptions(max_iter=5, fine_schedule_above_texels=0))
    assert torch.equal(new.height, old.height)
    assert {row["level"] for row in new.energy} == {0}


def test_the_short_schedule_reaches_the_finer_levels_and_keeps_the_accuracy():
    height, images = _large(64)
    opts = hfs.HfsOptions(max_iter=10, fine_schedule_above_texels=32, full_schedule_texels=32, fine_max_iter=4)
    res = hfs_solver.solve(images, EIGHT, opts=opts)
    fine = [row for row in res.energy if row["level"] == 0]
    assert {row["level"] for row in res.energy} == {0, 1}
    assert 0 < len(fine) <= 2 * 4 and {row["stage"] for row in fine} == {0, 1}  # fine_stages = 2
    # The short schedule smooths with the full schedule's last fine_stages lambdas.
    assert fine[0]["lambda"] == pytest.approx(opts.smoothness * opts.smoothness_decay)
    assert fine[-1]["lambda"] == pytest.approx(opts.smoothness * opts.smoothness_decay**2)
    assert res.height.shape == (64, 64) and res.residual.shape == (8, 64, 64)
    err = normal_error_stats(normals_from_height(res.height), normals_from_height(height))["normal_mean_deg"]
    assert err < 1.0


@pytest.mark.parametrize("specular", [0.0, 0.3])
def test_the_coarse_level_keeps_the_start_a_full_size_decision_keeps(specular, caplog):
    """Lambert: the baseline, no second solve; a glossy lobe: the flat start, at 64 as at 32."""
    _, images = _large(64, specular)
    kept = {}
    for above in (0, 32):
        caplog.clear()
        with caplog.at_level("INFO", logger="btftorch.hfs_solver"):
            opts = hfs.HfsOptions(max_iter=10, fine_schedule_above_texels=above, full_schedule_texels=32)
            hfs_solver.solve(images, EIGHT, opts=opts)
        decided = [
            r.getMessage().replace(",", "").split() for r in caplog.records if "from a flat start" in r.getMessage()
        ]
        kept[above] = (
            "baseline" if not decided else ("flat" if float(decided[0][-1]) < float(decided[0][5]) else "baseline")
        )
    assert kept[0] == kept[32] == ("flat" if specular else "baseline")


def test_the_size_options_reach_the_solver_from_the_config():
    from btftorch.config import SolverConfig

    opts = hfs.solver_options(SolverConfig(fine_max_iter=7, fine_schedule_above_texels=0, full_schedule_texels=64))
    assert (opts.fine_max_iter, opts.fine_schedule_above_texels, opts.full_schedule_texels) == (7, 0, 64)


@pytest.mark.parametrize(("side", "setting", "named"), [(257, 0, True), (256, 0, False), (257, 256, False)])
def test_a_large_hfs_job_names_the_size_aware_schedule_in_its_log(monkeypatch, caplog, side, setting, named):
    """Above LARGE_TEXELS a side, with the full schedule, the log names the setting that makes it
    about 10x faster (the solve itself is stubbed: only the stage's log is checked)."""
    samples = SampleSet(images=torch.rand(2, 3, side, 8), configs=torch.zeros(2, 4))
    monkeypatch.setattr(
        hfs, "recover", lambda s, sc, capture: hfs_solver.HfsResult(torch.zeros(side, 8), torch.zeros(3, side, 8))
    )
    with caplog.at_level("INFO", logger=hfs.log.name):
        hfs.run(samples, SolverConfig(method="hfs", fine_schedule_above_texels=setting))
    assert ("solver.fine_schedule_above_texels=256" in caplog.text) is named
