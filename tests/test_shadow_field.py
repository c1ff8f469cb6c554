"""Shadow fields (btftorch.render.shadow_field, render(shadow_method=...)) and the registered
transfer's reuse. Known answers: a flat plane is lit; a box's field is its analytic height
above the ray, S - h = max(0, h_box - t cot(theta_l)); the field's shadows are the march's on a
box and agree with it on procedural reliefs; "auto" picks the field by counted uses; the
transfer and residual give the values of the code before the reuse."""

from __future__ import annotations

import math

import pytest
import torch

from btftorch import btfsynth_methods, datasets, transfer
from btftorch.brdf import Brdf
from btftorch.configsets import sample_configs
from btftorch.conventions import direction
from btftorch.errors import BtfInputError
from btftorch.render import FIELD_BREAK_EVEN, ShadowFields, render, shadow_field


def cfg(*rows) -> torch.Tensor:
    return torch.deg2rad(torch.tensor(rows, dtype=torch.float32))


def light(theta: float, phi: float) -> torch.Tensor:
    return direction(torch.tensor([math.radians(theta)]), torch.tensor([math.radians(phi)])).float()


def box(shape=(24, 48), rows=(8, 15), cols=(30, 37), h=6.0) -> torch.Tensor:
    height = torch.zeros(shape)
    height[rows[0] : rows[1] + 1, cols[0] : cols[1] + 1] = h
    return height


def test_a_flat_plane_is_lit_everywhere():
    field = shadow_field(torch.zeros(16, 16), torch.cat((light(75, 30), light(45, 200))))
    assert field.shape == (2, 16, 16) and field.abs().max() == 0
    res = render(torch.zeros(16, 16), torch.ones(1, 16, 16), cfg([75, 30, 40, 10]), shadow_method="field")
    assert not res.shadow.any()


@pytest.mark.parametrize("boundary", ["periodic", "clamp"])
def test_the_field_of_a_box_is_its_height_above_the_ray(boundary):
    # Light from +x at 45 deg: a ground node c columns left of the box's first column sees the
    # box's near top edge at t = c, so S - h = max(0, 6 - c); the box's top is lit.
    theta = 45.0
    field = shadow_field(box(), light(theta, 0), boundary=boundary)[0]
    c = torch.arange(1, 30, dtype=torch.float32)
    expected = (6.0 - c / math.tan(math.radians(theta))).clamp_min(0)
    for r in range(8, 16):
        torch.testing.assert_close(field[r, 30 - c.long()], expected, atol=1e-4, rtol=0)
    assert field[8:16, 30:38].abs().max() < 1e-4
    assert field[:7].abs().max() < 1e-4 and field[17:].abs().max() < 1e-4  # rows the box does not reach
    # With clamp the map does not wrap: nothing right of the box is shadowed from its left side.
    margin = shadow_field(box(), light(theta, 0), boundary=boundary, margin=3)[0]
    assert margin.shape == ((30, 54) if boundary == "clamp" else (24, 48))


@pytest.mark.parametrize("boundary", ["periodic", "clamp"])
def test_field_shadows_of_a_box_are_the_marchs(boundary):
    configs = cfg([45, 0, 0, 0], [60, 90, 30, 45], [30, 200, 20, 300], [75, 135, 60, 10])
    exact = render(box(), torch.ones(1, 24, 48), configs, boundary=boundary)
    field = render(box(), torch.ones(1, 24, 48), configs, boundary=boundary, shadow_method="field")
    assert exact.shadow.sum() > 100
    assert torch.equal(exact.shadow, field.shadow) and torch.equal(exact.images, field.images)


@pytest.mark.parametrize("family", ["stones", "cracks"])
def test_field_shadows_agree_with_the_march_on_reliefs(family):
    truth = datasets.synthetic_truth(family, (64, 64), seed=0)
    torch.manual_seed(0)
    lights = torch.tensor([[60.0, 30.0], [75.0, 150.0], [45.0, 260.0]])
    views = torch.rand(6, 2) * torch.tensor([60.0, 360.0])
    configs = torch.deg2rad(torch.cat((lights.repeat_interleave(6, 0), views.repeat(3, 1)), 1))
    exact = render(truth.height, truth.albedo, configs)
    field = render(truth.height, truth.albedo, configs, shadow_method="field")
    assert exact.shadow.float().mean() > 0.01
    assert (exact.shadow == field.shadow).float().mean() > 0.9995
    assert torch.equal(exact.hit, field.hit)


def test_auto_gives_a_field_to_the_lights_used_often_enough():
    uses = math.ceil(FIELD_BREAK_EVEN)
    often, seldom = (50.0, 30.0), (40.0, 200.0)
    planned = cfg(*[[*often, 10.0 * i, 0] for i in range(uses)], *[[*seldom, 10.0 * i, 0] for i in range(uses - 1)])
    fields = ShadowFields(box(), planned=planned)
    keys = [tuple(x) for x in planned[:, :2].tolist()]
    assert fields.chosen(keys) == {keys[0]}
    # A render of one configuration of each light: the field counts the planned uses, not the call's.
    res = render(box(), torch.ones(1, 24, 48), planned[[0, -1]], shadow_method="auto", shadow_fields=fields)
    assert list(fields._kept) == [keys[0]]
    assert torch.equal(res.shadow, render(box(), torch.ones(1, 24, 48), planned[[0, -1]]).shadow)
    # Without a plan the call's own configurations are counted.
    alone = ShadowFields(box())
    render(box(), torch.ones(1, 24, 48), planned, shadow_method="auto", shadow_fields=alone)
    assert list(alone._kept) == [keys[0]]
    # A budget of no bytes: every light is marched.
    assert ShadowFields(box(), planned=planned, max_bytes=0).chosen(keys) == set()


def test_bad_shadow_arguments_name_themselves():
    with pytest.raises(BtfInputError, match="shadow_method"):
        render(box(), torch.ones(1, 24, 48), cfg([45, 0, 0, 0]), shadow_method="rays")
    with pytest.raises(BtfInputError, match="shadow_fields"):
        render(box(), torch.ones(1, 24, 48), cfg([45, 0, 0, 0]), shadow_fields=ShadowFields(torch.zeros(24, 48)))
    with pytest.raises(BtfInputError, match="supersample"):
        ShadowFields(box(), supersample=0)


SAMPLES = torch.deg2rad(
    torch.tensor(
        [[30, 0, 0, 0], [40, 90, 20, 45], [50, 180, 30, 200], [35, 270, 10, 120], [60, 45, 40, 300], [45, 135, 25, 10]],
        dtype=torch.float64,
    )
)
TARGETS = torch.deg2rad(
    torch.tensor([[20, 10, 30, 60], [50, 100, 30, 60], [70, 200, 30, 60], [40, 300, 15, 0]], dtype=torch.float64)
)


@pytest.mark.parametrize(
    ("method", "total", "pixel"),
    [
        ("transfer", 5791.752476983275, [0.8117, 0.419392, 0.346489, 1.065374]),
        # the kriged residual's values (its weights replaced the averaged ones after the reuse)
        ("residual", 5560.8418849520385, [0.794073, 0.447077, 0.389129, 0.832166]),
    ],
)
def test_the_registered_methods_give_the_values_before_the_reuse(method, total, pixel):
    # Values of the code before the lookups were shared and the samples prepared once a job.
    truth = datasets.synthetic_truth("stones", (32, 32), seed=1)
    images = render(truth.height, truth.albedo, SAMPLES.float(), brdf=Brdf(specular=0.3, roughness=0.2)).images
    out = btfsynth_methods.synthesize_btf(
        TARGETS, images, SAMPLES, height=truth.height, albedo=truth.albedo, method=method, rotate=False, k=3, batch=3,
        shadow_method="march",
    )[0]  # fmt: skip
    assert float(out.double().sum()) == pytest.approx(total, rel=1e-9)
    torch.testing.assert_close(out[:, 0, 5, 7], torch.tensor(pixel), atol=1e-6, rtol=0)


def test_shared_lookups_equal_each_target_alone():
    truth = datasets.synthetic_truth("stones", (32, 32), seed=2)
    images = render(truth.height, truth.albedo, SAMPLES.float(), brdf=Brdf(specular=0.3, roughness=0.2)).images
    model = render(truth.height, truth.albedo, SAMPLES.float())
    known = transfer.samples(images, model, SAMPLES)
    made = render(truth.height, truth.albedo, TARGETS.float())
    nearest = torch.tensor([[0, 1, 2], [1, 2, 3], [1, 4, 5], [0, 3, 5]])
    weights = torch.tensor([[0.5, 0.3, 0.2]]).expand(4, 3)
    coverage = torch.tensor([0.2, 0.5, 1.0, 0.0])
    distance = torch.rand(4, 6, generator=torch.Generator().manual_seed(0))
    both = transfer.transfer(made, nearest, weights, coverage, known), transfer.residual(made, distance, known)
    for i in range(4):
        one = made._replace(images=made.images[i : i + 1], hit=made.hit[i : i + 1], shadow=made.shadow[i : i + 1])
        alone = transfer.transfer(one, nearest[i : i + 1], weights[i : i + 1], coverage[i : i + 1], known)
        assert torch.equal(both[0][i : i + 1], alone)
        assert torch.equal(both[1][i : i + 1], transfer.residual(one, distance[i : i + 1], known))


def test_a_resumed_job_renders_what_a_fresh_one_does():
    # One light recurs in 4 targets: the fresh job gives it a shadow field. A resumed job with
    # one target left counts the job's planned configurations, not only what is left, so it
    # uses the field too; marched, two of these images differ from the field's (steep stones,
    # a 75 degree light), which is what the test would catch.
    synthesize_btf = btfsynth_methods.synthesize_btf
    truth = datasets.synthetic_truth("stones", (48, 48), seed=0)
    samples = datasets.render_samples(truth, sample_configs("random", 6, seed=0, max_theta_l=75, max_theta_v=60))
    views = [(0, 0), (30, 60), (45, 200), (60, 300)]
    targets = torch.deg2rad(torch.tensor([[75.0, 40.0, *v] for v in views], dtype=torch.float64))
    kw = dict(height=truth.height, albedo=truth.albedo, brdf=truth.brdf, method="render", rotate=False, economy=False)
    fresh = synthesize_btf(targets, samples.images, samples.configs, **kw)[0]
    marched = synthesize_btf(targets[2:], samples.images, samples.configs, shadow_method="march", **kw)[0]
    resumed = synthesize_btf(targets[2:], samples.images, samples.configs, planned=targets, **kw)[0]
    assert not torch.equal(fresh[2:], marched)
    assert torch.equal(fresh[2:], resumed)
