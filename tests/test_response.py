"""The values' exponent (a display-encoded capture's tone curve): chosen by the samples' leave-one-out,
only for display-encoded object captures, carried by the recovery, and undone by the btfsynth stage."""

from __future__ import annotations

import json
import math

import pytest
import torch
from test_light_distance import SIDE, _albedo, _bumps, _configs, _lights, _lit

from btftorch import btfsynth_methods, hfs, photometric
from btftorch.config import SolverConfig
from btftorch.metrics import angular_error
from btftorch.samplesets import SampleSet, read_sampleset, write_sampleset


def _toned(exponent: float, sides: float = math.inf) -> torch.Tensor:
    """The Lambertian images of the bumps as a camera whose tone curve is a power writes them:
    the values raised to 1 / exponent (so that raising them to `exponent` gives radiance)."""
    return _lit(sides * SIDE) ** (1 / exponent)


@pytest.mark.parametrize("exponent", [1.0, 0.65, 0.5])
def test_the_exponent_chosen_undoes_a_power_tone_curve(exponent):
    chosen, distance, errors = photometric.choose_response(_toned(exponent), _lights(), distance=math.inf)
    assert chosen == exponent and distance == math.inf
    assert errors[exponent] < 1e-6 * max(errors.values())  # exact there: a Lambertian fit


def test_the_exponent_and_the_lights_distance_are_chosen_together():
    chosen, distance, _ = photometric.choose_response(_toned(0.5, 6.0), _lights())
    assert chosen == 0.5 and distance == pytest.approx(5.7 * SIDE)
    assert photometric.choose_response(_toned(0.5)[:5], _lights()[:5]) == (1.0, math.inf, {})


def test_glints_left_out_of_the_judgement_do_not_pass_for_a_tone_curve():
    # Lambertian bumps with a sharp highlight (Blinn-Phong, exponent 200) and no tone curve:
    # judged on every sample, a power below 1 sharpens the lobe toward the glints and wins;
    # with each pixel's brightest (and darkest) sample out, as the solver leaves them, 1 wins.
    lights, normals = _lights(), _bumps()
    half = torch.nn.functional.normalize(lights + torch.tensor([0.0, 0.0, 1.0]), dim=1)
    glints = torch.einsum("ki,ihw->khw", half, normals).clamp_min(0) ** 200
    glossy = _lit(math.inf) + glints[:, None]
    assert photometric.choose_response(glossy, lights, distance=math.inf)[0] < 1.0
    chosen, _, errors = photometric.choose_response(glossy, lights, distance=math.inf, trim=0.2)
    assert chosen == 1.0 and errors[1.0] < 0.5 * min(e for p, e in errors.items() if p != 1.0)


def test_the_trimmed_leave_one_out_of_a_lambertian_capture_is_exact_and_the_untrimmed_is_unchanged():
    field = photometric.light_vectors(_lights(), (SIDE, SIDE), math.inf)
    lit = _lit(math.inf)
    assert photometric.leave_one_out_error(lit, field, trim=0.2) < 1e-12
    # One sample per pixel made a glint: trimmed, it is left out; untrimmed, it is an error.
    glint = lit.clone()
    glint[3] += 2.0
    assert photometric.leave_one_out_error(glint, field, trim=0.2) < 1e-12
    assert photometric.leave_one_out_error(glint, field) > 1e-3


def _samples(images: torch.Tensor, *, display_encoded: bool) -> SampleSet:
    return SampleSet(images=images, configs=_configs(), meta={"display_encoded": True} if display_encoded else {})


def test_only_a_display_encoded_object_capture_has_its_values_raised():
    toned = _toned(0.5)
    recovered = hfs.recover(_samples(toned, display_encoded=True), SolverConfig(trim=0.0), capture="object")
    assert recovered.response == 0.5 and recovered.light_distance == math.inf
    # Raised, the values are Lambertian again: the normals and albedo come back.
    assert angular_error(recovered.normals, _bumps()).mean() < 0.05
    assert torch.allclose(recovered.albedo, _albedo(), atol=1e-3)
    linear = hfs.recover(_samples(toned, display_encoded=False), SolverConfig(trim=0.0), capture="object")
    assert linear.response == 1.0 and angular_error(linear.normals, _bumps()).mean() > 1.0
    baseline = hfs.recover(
        _samples(toned, display_encoded=True), SolverConfig(method="baseline", light_distance="inf"), capture="object"
    )
    assert baseline.response == 1.0  # plain least squares takes the values as decoded
    assert hfs.light_model(_samples(toned, display_encoded=True), "auto", "auto", capture="tile") == (math.inf, 1.0)
    given = hfs.recover(
        _samples(toned, display_encoded=False), SolverConfig(trim=0.0, response="0.5"), capture="object"
    )
    assert given.response == 0.5 and angular_error(given.normals, _bumps()).mean() < 0.05


def test_jpeg_and_png_are_display_encoded_and_exr_is_not(tmp_path):
    samples = SampleSet(images=_lit(math.inf).clamp(0, 1), configs=_configs())
    for ext, encoded in (("png", True), ("exr", False)):
        write_sampleset(tmp_path / ext, samples, ext=ext)
        assert read_sampleset(tmp_path / ext).meta.get("display_encoded", False) is encoded


def _render(images: torch.Tensor, albedo: torch.Tensor, response: float, method: str = "render") -> torch.Tensor:
    return btfsynth_methods.synthesize_btf(
        _configs(),
        images,
        _configs(),
        height=torch.zeros(SIDE, SIDE),  # flat: nothing casts a shadow, the normals shade
        albedo=albedo,
        normals=_bumps(),
        method=method,
        periodic=False,
        rotate=False,
        response=response,
    )[0]


@pytest.mark.parametrize("method", ["render", "residual", "hybrid"])
def test_the_btf_is_made_in_the_modelled_space_and_returned_in_the_samples(method):
    toned = _toned(0.5)
    # The albedo of the raised values renders them exactly; the BTF is back in the samples' values.
    assert (_render(toned, _albedo(), 0.5, method) - toned).abs().max() < 2e-3
    if method == "render":
        assert (_render(toned, _albedo(), 1.0) - toned).abs().max() > 0.05
        with pytest.raises(Exception, match="response"):
            _render(toned, _albedo(), 0.0)


def test_the_exponent_is_recorded_and_a_later_job_reads_it_back(tmp_path):
    samples = _samples(_toned(0.65), display_encoded=True)
    outputs = hfs.run(samples, SolverConfig(trim=0.0), capture="object")
    assert outputs.figures["response"] == 0.65
    (tmp_path / "metrics.json").write_text(json.dumps({"stages": {"hfs": outputs.figures}}))
    hfs.write_outputs(tmp_path / "hfs", outputs.result, samples.configs_degrees(), contact_max=8)
    assert hfs.load_outputs(tmp_path).response == 0.65
