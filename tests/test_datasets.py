"""Datasets: configuration specs, synthetic ground truth, user height maps."""

import json

import pytest
import torch
from hydra import compose, initialize_config_module

from btftorch import app, datasets
from btftorch.checks import check_config
from btftorch.configsets import parse_configs, sample_configs
from btftorch.datasets import heightmap_truth, render_samples, synthetic_truth, write_truth_btf
from btftorch.errors import BtfInputError
from btftorch.io import read_exr, write_exr, write_height
from btftorch.render import render


def test_ubo81_spec_is_the_full_81_by_81_set():
    c = parse_configs("ubo81")
    assert c.shape == (6561, 4)
    assert len(torch.unique(c[:, 2:], dim=0)) == 81 and len(torch.unique(c[:, :2], dim=0)) == 81
    assert torch.equal(parse_configs("ubo81:10"), c[::10])


def test_every_ubo81_subset_is_spread_over_lights_and_views():
    full = parse_configs("ubo81")
    for stride in range(1, 6562):
        configs = parse_configs(f"ubo81:{stride}")
        wanted = min(81, len(configs))
        assert len(configs) == -(-6561 // stride)
        assert len(torch.unique(configs, dim=0)) == len(configs)
        assert len(torch.unique(configs[:, :2], dim=0)) >= wanted, stride  # lights
        assert len(torch.unique(configs[:, 2:], dim=0)) >= wanted, stride  # views
    assert torch.equal(parse_configs("ubo81:41"), full[::41])  # a stride prime to 3: every 41st, as before


def test_json_and_csv_config_files(tmp_path):
    rows = [[30.0, 0.0, 15.0, 90.0], [45.0, 180.0, 0.0, 0.0]]
    (tmp_path / "a.json").write_text(json.dumps(rows))
    (tmp_path / "b.json").write_text(json.dumps([dict(zip(["theta_l", "phi_l", "theta_v", "phi_v"], r)) for r in rows]))
    (tmp_path / "c.csv").write_text(
        "phi_v,theta_v,phi_l,theta_l\n" + "\n".join(f"{r[3]},{r[2]},{r[1]},{r[0]}" for r in rows)
    )
    (tmp_path / "d.csv").write_text("\n".join(",".join(map(str, r)) for r in rows))
    for name in ("a.json", "b.json", "c.csv", "d.csv"):
        assert parse_configs(str(tmp_path / name)).tolist() == rows, name


@pytest.mark.parametrize(
    "spec, content, match",
    [
        ("ubo81:0", None, "stride"),
        ("sphere42", None, "neither a direction set"),
        ("missing.json", None, "does not exist"),
        ("bad.json", "{not json", "cannot read"),
        ("steep.csv", "95,0,0,0", "theta"),
        ("short.csv", "10,0,0", "rows of theta_l"),
    ],
)
def test_bad_config_specs_name_the_key_and_the_problem(tmp_path, spec, content, match):
    if content is not None:
        (tmp_path / spec).write_text(content)
    path = str(tmp_path / spec) if content is not None or spec.endswith("json") else spec
    with pytest.raises(BtfInputError, match=match) as err:
        parse_configs(path, key="configs")
    assert "configs" in str(err.value)


@pytest.mark.parametrize("kind", ["random", "rti", "ubo81"])
def test_sample_configs_are_seeded_and_within_limits(kind):
    a = sample_configs(kind, 20, seed=3, max_theta_l=70, max_theta_v=45)
    b = sample_configs(kind, 20, seed=3, max_theta_l=70, max_theta_v=45)
    c = sample_configs(kind, 20, seed=4, max_theta_l=70, max_theta_v=45)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.shape == (20, 4) and (a[:, 0] <= 70).all() and (a[:, 2] <= 45).all()
    if kind == "rti":
        assert (a[:, 2] == 0).all()


def test_synthetic_samples_equal_a_direct_render_plus_noise_is_seeded():
    truth = synthetic_truth("bumps", (32, 32), seed=1, albedo="height")
    cfg = torch.tensor([[40.0, 10.0, 20.0, 100.0], [60.0, 250.0, 0.0, 0.0]], dtype=torch.float64)
    s = render_samples(truth, cfg)
    direct = render(truth.height, truth.albedo, torch.deg2rad(cfg), brdf=truth.brdf).images
    assert torch.equal(s.images, direct)
    n1, n2 = render_samples(truth, cfg, noise=0.01, seed=5), render_samples(truth, cfg, noise=0.01, seed=5)
    assert torch.equal(n1.images, n2.images)
    assert 0.005 < (n1.images - direct).std() < 0.02


def test_heightmap_truth_is_zero_mean_and_rejects_nan(tmp_path):
    h = torch.full((10, 12), 5.0)
    h[2:4, 3:6] = 8.0
    write_height(tmp_path / "h.exr", h)
    truth = heightmap_truth(str(tmp_path / "h.exr"))
    assert abs(truth.height.mean().item()) < 1e-6
    assert truth.albedo.shape == (3, 10, 12)
    h[0, 0] = float("nan")
    write_height(tmp_path / "nan.exr", h)
    with pytest.raises(BtfInputError, match="NaN"):
        heightmap_truth(str(tmp_path / "nan.exr"))


def test_a_16_bit_png_height_map_is_scaled_to_texels(tmp_path):
    from btftorch.io import write_image

    unit = torch.linspace(0, 1, 32 * 32).reshape(32, 32)
    write_image(tmp_path / "height16.png", unit[None], bits=16, srgb=False)
    truth = heightmap_truth(str(tmp_path / "height16.png"), height_scale=12.0)
    expected = unit * 12.0
    torch.testing.assert_close(truth.height, expected - expected.mean(), atol=12.0 / 65535, rtol=0)
    app.register_configs()
    with initialize_config_module(version_base="1.3", config_module="btftorch.conf"):
        overrides = ["dataset=heightmap", f"dataset.height={tmp_path / 'height16.png'}", "dataset.height_scale=0"]
        cfg = app.to_config(compose(config_name="config", overrides=overrides))
    with pytest.raises(BtfInputError, match="dataset.height_scale"):
        check_config(cfg)


def _truth_and_configs():
    truth = synthetic_truth("stones", (12, 10), seed=0)
    # ubo81 configurations of three views, the views out of order.
    configs = torch.deg2rad(
        parse_configs("ubo81")[torch.cat((torch.arange(400, 410), torch.arange(0, 7), torch.arange(81, 86)))]
    )
    return truth, configs[torch.randperm(len(configs), generator=torch.Generator().manual_seed(0))]


def test_the_streamed_truth_is_the_render_image_by_image(tmp_path):
    truth, configs = _truth_and_configs()
    made = render(truth.height, truth.albedo, configs, brdf=truth.brdf)
    # Chunks of 4 configurations: several, and views split across them.
    btf, shadow = write_truth_btf(tmp_path, truth, configs, chunk_pixels=4 * 120)
    assert len(btf) == len(configs) and torch.equal(btf.configs, configs)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(btf.names)  # no manifest: the caller's
    for i in range(len(configs)):
        assert torch.equal(read_exr(tmp_path / btf.names[i]), made.images[i])
    assert torch.equal(btf.read([3, 1]), made.images[[3, 1]])
    assert torch.equal(shadow, made.shadow)


def test_a_killed_truth_write_resumes_to_the_same_files(tmp_path, monkeypatch):
    truth, configs = _truth_and_configs()
    whole, whole_shadow = write_truth_btf(tmp_path / "whole", truth, configs, chunk_pixels=4 * 120)
    killed, written = tmp_path / "killed", []

    def dies_in_the_third_chunk(path, image):
        if len(written) == 9:
            raise KeyboardInterrupt  # the kill, part way through the third chunk of 4
        write_exr(path, image)
        written.append(path)

    monkeypatch.setattr(datasets, "write_exr", dies_in_the_third_chunk)
    with pytest.raises(KeyboardInterrupt):
        write_truth_btf(killed, truth, configs, chunk_pixels=4 * 120)
    monkeypatch.undo()
    first = {p.name: p.stat().st_mtime_ns for p in killed.iterdir()}
    assert len(first) == 9
    btf, shadow = write_truth_btf(killed, truth, configs, chunk_pixels=4 * 120, resume=True)
    assert sorted(p.name for p in killed.iterdir()) == sorted(whole.names) == sorted(btf.names)
    assert all((killed / name).stat().st_mtime_ns == t for name, t in first.items())  # kept, not made again
    for name in whole.names:
        assert torch.equal(read_exr(killed / name), read_exr(tmp_path / "whole" / name))
    assert torch.equal(shadow, whole_shadow)
