"""Near lights (an RTI dome's): the per-texel light vectors, photometric stereo under them, the
distance an object capture's samples say, and the renders that carry it (btftorch.photometric)."""

from __future__ import annotations

import json
import math

import pytest
import torch

from btftorch import btfsynth_methods, hfs, photometric
from btftorch.config import SolverConfig
from btftorch.geometry import light_vectors
from btftorch.metrics import angular_error
from btftorch.samplesets import SampleSet

SIDE = 32
#: Eight lights over the dome, one fixed view (theta_l, phi_l degrees).
EIGHT = [(20, 0), (35, 90), (35, 270), (50, 45), (50, 180), (60, 135), (60, 315), (40, 225)]


def _configs() -> torch.Tensor:
    return torch.deg2rad(torch.tensor([[t, p, 0.0, 0.0] for t, p in EIGHT], dtype=torch.float64))


def _lights() -> torch.Tensor:
    return photometric.light_matrix(_configs())


def _bumps() -> torch.Tensor:
    """Unit normals (3, SIDE, SIDE) of a gentle bumpy surface, every light in front of every texel."""
    rows, cols = torch.meshgrid(torch.arange(SIDE * 1.0), torch.arange(SIDE * 1.0), indexing="ij")
    slope_x = 0.25 * torch.sin(cols / 3.0)
    slope_y = 0.2 * torch.cos(rows / 4.0 + cols / 7.0)
    return torch.nn.functional.normalize(torch.stack((-slope_x, -slope_y, torch.ones_like(rows))), dim=0)


def _albedo() -> torch.Tensor:
    rows, cols = torch.meshgrid(torch.arange(SIDE * 1.0), torch.arange(SIDE * 1.0), indexing="ij")
    return (0.5 + 0.2 * torch.sin(rows / 5.0) * torch.cos(cols / 6.0)).expand(3, -1, -1).clone()


def _lit(distance: float, normals: torch.Tensor | None = None) -> torch.Tensor:
    """Lambertian images (8, 3, SIDE, SIDE) of the bumps under the lights at `distance` texels."""
    normals = _bumps() if normals is None else normals
    vectors = light_vectors(_lights(), (SIDE, SIDE), distance)
    return _albedo()[None] * (vectors * normals[None]).sum(1, keepdim=True).clamp_min(0)


def test_light_vectors_point_from_each_texel_to_the_light_and_fall_off_with_its_square():
    lights = _lights()
    distance = 50.0
    vectors = light_vectors(lights, (SIDE, SIDE), distance)
    row, col = 3, 27  # x = 27 - 15.5 texels right of the centre, y = 15.5 - 3 up
    texel = torch.tensor([col - (SIDE - 1) / 2, (SIDE - 1) / 2 - row, 0.0])
    to_light = distance * lights - texel
    expected = to_light / to_light.norm(dim=1, keepdim=True) * (distance / to_light.norm(dim=1, keepdim=True)) ** 2
    assert torch.allclose(vectors[:, :, row, col], expected, atol=1e-6)
    assert torch.equal(light_vectors(lights, (SIDE, SIDE), math.inf)[:, :, row, col], lights)


def test_photometric_stereo_under_near_lights_recovers_the_normals_distant_lights_miss():
    images, truth = _lit(2.5 * SIDE), _bumps()
    near = light_vectors(_lights(), (SIDE, SIDE), 2.5 * SIDE)
    normals, albedo = photometric.photometric_stereo(images, near)
    assert angular_error(normals, truth).max() < 0.05 and torch.allclose(albedo, _albedo(), atol=1e-4)
    distant, _ = photometric.photometric_stereo(images, _lights())
    assert angular_error(distant, truth).mean() > 1.0  # degrees: the field's drift read as relief


@pytest.mark.parametrize("sides", [3.0, 6.0, 10.0])
def test_the_distance_chosen_is_the_tried_one_nearest_the_lights(sides):
    distance, errors = photometric.choose_light_distance(_lit(sides * SIDE), _lights())
    tried = sorted(errors, key=lambda d: abs(math.log(d / (sides * SIDE))) if math.isfinite(d) else math.inf)
    assert distance == tried[0] and errors[distance] < 0.5 * errors[math.inf]


def test_distant_lights_stay_distant_and_so_do_lights_nearer_than_any_tried():
    assert photometric.choose_light_distance(_lit(math.inf), _lights())[0] == math.inf
    # Still falling at the nearest distance tried: nothing located (pot2's case).
    nearest = photometric.LIGHT_DISTANCES[-1] * SIDE
    distance, errors = photometric.choose_light_distance(_lit(0.6 * nearest), _lights())
    assert distance == math.inf and min(errors, key=errors.get) == nearest
    assert photometric.choose_light_distance(_lit(6.0 * SIDE)[:5], _lights()[:5]) == (math.inf, {})


def test_an_object_lit_by_a_dome_is_recovered_under_the_distance_its_samples_say():
    samples = SampleSet(images=_lit(6.0 * SIDE), configs=_configs())
    auto = hfs.recover(samples, SolverConfig(trim=0.0), capture="object")
    assert auto.light_distance == pytest.approx(5.7 * SIDE)
    distant = hfs.recover(samples, SolverConfig(trim=0.0, light_distance="inf"), capture="object")
    given = hfs.recover(samples, SolverConfig(trim=0.0, light_distance=str(6.0 * SIDE)), capture="object")
    assert distant.light_distance == math.inf and given.light_distance == 6.0 * SIDE
    errors = [angular_error(r.normals, _bumps()).mean() for r in (auto, distant, given)]
    assert errors[2] < 0.05 < errors[0] < 0.25 * errors[1]  # degrees; float32 acos rounds to 0.03
    tile = hfs.light_model(samples, "auto", "auto", capture="tile")
    assert tile == (math.inf, 1.0)  # a tile's lights are distant, its values as decoded


def test_the_render_of_a_near_lit_recovery_reproduces_its_samples():
    distance = 4.0 * SIDE
    images = _lit(distance)

    def rendered(light_distance: float) -> torch.Tensor:
        return btfsynth_methods.synthesize_btf(
            _configs(),
            images,
            _configs(),
            height=torch.zeros(SIDE, SIDE),  # flat: nothing casts a shadow, the normals shade
            albedo=_albedo(),
            normals=_bumps(),
            method="render",
            periodic=False,
            rotate=False,
            light_distance=light_distance,
        )[0]

    assert (rendered(distance) - images).abs().max() < 1e-4
    assert (rendered(math.inf) - images).abs().max() > 0.02


@pytest.mark.parametrize("sides", [6.0, math.inf])
def test_the_distance_is_recorded_and_a_later_job_reads_it_back(tmp_path, sides):
    samples = SampleSet(images=_lit(sides * SIDE), configs=_configs())
    outputs = hfs.run(samples, SolverConfig(), capture="object")
    recorded = json.loads(json.dumps({"stages": {"hfs": outputs.figures}}))  # JSON has no infinity
    assert (recorded["stages"]["hfs"]["light_distance"] is None) == math.isinf(sides)
    (tmp_path / "metrics.json").write_text(json.dumps(recorded))
    hfs.write_outputs(tmp_path / "hfs", outputs.result, samples.configs_degrees(), contact_max=8)
    assert hfs.load_outputs(tmp_path).light_distance == outputs.result.light_distance


@pytest.mark.parametrize("distance", [math.inf, 40.0])
def test_light_vectors_at_a_stride_are_the_full_field_subsampled(distance):
    full = light_vectors(_lights(), (31, 26), distance)
    for stride in (1, 2, 3):
        # equal to rounding: the norm's vectorised sum may take another order on another shape
        torch.testing.assert_close(
            light_vectors(_lights(), (31, 26), distance, stride=stride), full[..., ::stride, ::stride]
        )


def test_normal_matrices_and_quadratic_forms_are_the_sums_they_stand_for():
    generator = torch.Generator().manual_seed(0)
    lights = torch.randn(9, 3, 50, generator=generator, dtype=torch.float64)
    keep = torch.rand(9, 50, generator=generator, dtype=torch.float64)
    matrices = photometric.normal_matrices(lights, keep)
    torch.testing.assert_close(matrices, torch.einsum("kp,kip,kjp->pij", keep, lights, lights))
    torch.testing.assert_close(
        photometric.quadratic_forms(lights, matrices), torch.einsum("kip,pij,kjp->kp", lights, matrices, lights)
    )
