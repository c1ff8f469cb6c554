"""The `device` setting, and tensors made where the inputs are.

No GPU here: the compute functions run with torch's default device set to "meta" and real CPU
inputs. A factory call that forgot its device= (torch.zeros(n), torch.arange(n), ...) then
makes a meta tensor, and the first operation that mixes it with a CPU tensor raises, so a run
that passes makes every tensor on its inputs' device, as it must for CUDA inputs. Procedural
maps and configuration sets are made on the CPU by design (seeded CPU generators: a seed makes
the same values everywhere), and stages move them; they pass here because they say so.
"""

import contextlib
import json

import pytest
import torch

from btftorch import app, btfsynth, checks, datasets, heightsynth, hfs, pipeline, scene
from btftorch.btfsynth_methods import synthesize_btf
from btftorch.config import BtfsynthConfig, HeightsynthConfig, RenderConfig, SceneConfig, SolverConfig
from btftorch.configsets import sample_configs
from btftorch.conventions import resolve_device, to_device
from btftorch.errors import BtfInputError
from btftorch.regress import compose
from btftorch.render import render

SOLVER = SolverConfig(max_iter=3, stages=1)
TINY = ["dataset.size=[16,16]", "dataset.samples.count=4", "configs=ubo81:729", "output.contact_sheet=false"]


@pytest.fixture(scope="module", autouse=True)
def _registered():
    app.register_configs()


@contextlib.contextmanager
def factories_on_meta():
    """torch's default device "meta" inside, restored however the block ends."""
    torch.set_default_device("meta")
    try:
        yield
    finally:
        torch.set_default_device(None)


def _on_cpu(*tensors):
    assert all(t.device.type == "cpu" for t in tensors)


@pytest.fixture(scope="module")
def material():
    """A tiny synthetic tile, its samples (8 lights, normal view) and the recovery from them."""
    truth = datasets.synthetic_truth("stones", (24, 24), seed=0)
    samples = datasets.render_samples(truth, sample_configs("random", 8, seed=0, max_theta_l=60, max_theta_v=0))
    return truth, samples, hfs.recover(samples, SOLVER)


@pytest.fixture(scope="module")
def targets():
    return torch.deg2rad(sample_configs("random", 3, seed=1, max_theta_l=60, max_theta_v=45)).float()


@pytest.mark.parametrize("shadow_method", ["march", "field"])
@pytest.mark.parametrize("boundary", ["periodic", "clamp"])
def test_render_makes_every_tensor_on_its_inputs_device(material, targets, boundary, shadow_method):
    truth = material[0]
    for options in ({}, {"method": "fixed", "interpolation": "bicubic"}):
        kwargs = dict(brdf=truth.brdf, boundary=boundary, shadow_method=shadow_method, **options)
        expected = render(truth.height, truth.albedo, targets, **kwargs)
        with factories_on_meta():
            made = render(truth.height, truth.albedo, targets, **kwargs)
        _on_cpu(made.images, made.hit, made.shadow)
        assert torch.equal(made.images, expected.images) and torch.equal(made.shadow, expected.shadow)


@pytest.mark.parametrize(
    ("method", "capture"), [("auto", "tile"), ("photometric", "object"), ("baseline", "tile"), ("baseline", "object")]
)
def test_hfs_recover_makes_every_tensor_on_its_inputs_device(material, method, capture):
    samples = material[1]
    sc = SolverConfig(method=method, max_iter=3, stages=1)
    with factories_on_meta():
        result = hfs.recover(samples, sc, capture=capture)
    _on_cpu(result.height, result.albedo)
    assert torch.equal(result.height, hfs.recover(samples, sc, capture=capture).height)


def test_hfs_scores_on_its_inputs_device(material):
    truth, _, recovered = material
    with factories_on_meta():
        figures = hfs.score(recovered, truth, heldout=2, seed=0, render_cfg=RenderConfig())
    assert figures == hfs.score(recovered, truth, heldout=2, seed=0, render_cfg=RenderConfig())


@pytest.mark.parametrize(
    ("method", "mode"),
    [(m, "reconstruct") for m in ("nearest", "blend", "render", "transfer", "residual", "hybrid", "blockcopy")]
    + [("blockcopy", "synthesize"), ("render", "synthesize"), ("transfer", "near lights")],
)
def test_synthesize_btf_makes_every_tensor_on_its_inputs_device(material, targets, method, mode):
    _, samples, recovered = material
    height, albedo = recovered.height, recovered.albedo
    if mode == "synthesize":  # a new surface of another size
        height, albedo = height[:16, :20].contiguous(), albedo[:, :16, :20].contiguous()
    kwargs = dict(height=height, albedo=albedo, method=method, block_sizes=(8, 4), search_radius=4)
    if mode == "near lights":  # an RTI dome's: the model's renders scaled texel by texel
        kwargs["light_distance"] = 100.0
    else:
        kwargs["mode"] = mode
    with factories_on_meta():
        images, refs, _ = synthesize_btf(targets, samples.images, samples.configs, **kwargs)
    _on_cpu(images, refs.distance)
    assert images.shape == (len(targets), 3, *height.shape)


@pytest.mark.parametrize("method", ["fast", "exhaustive"])
def test_heightsynth_makes_every_tensor_on_its_inputs_device(material, method):
    hc = HeightsynthConfig(size=[20, 28], patch=5, levels=2, method=method)
    with factories_on_meta():
        outputs = heightsynth.run(hc, material[2])
    _on_cpu(outputs.surface.height, outputs.surface.albedo)
    # the seeded draws come from the CPU generator, as before
    assert torch.equal(outputs.surface.height, heightsynth.run(hc, material[2]).surface.height)


@pytest.mark.parametrize("path", ["cast", "btf"])
def test_the_scene_stage_makes_every_tensor_on_its_inputs_device(material, path):
    truth, samples, recovered = material
    sc = SceneConfig(shapes=["plane", "sphere"], size=[12, 12], tolerance_deg=30.0, texels_per_unit=8.0, path=path)
    with factories_on_meta():
        outputs = scene.run(
            sc, BtfsynthConfig(method="render"), samples=samples, isotropic=True, recovered=recovered, truth=truth
        )
    _on_cpu(*(picture for pair in outputs.pictures.values() for picture in pair))


def test_the_dataset_stage_makes_its_truth_and_samples_on_the_device():
    with factories_on_meta():
        truth = datasets.synthetic_truth("stones", (16, 16), seed=0)
        samples = datasets.render_samples(
            truth, sample_configs("random", 4, seed=0, max_theta_l=60, max_theta_v=30), noise=0.01, seed=2
        )
        ds = app.to_config(compose(TINY)).dataset
        outputs = datasets.run(
            ds, RenderConfig(), truth_configs_deg=sample_configs("random", 2, seed=3, max_theta_l=60, max_theta_v=30)
        )
    _on_cpu(truth.height, truth.albedo, samples.images, samples.configs, outputs.data.samples.images)
    _on_cpu(outputs.truth_configs)


def test_btfsynth_auto_scores_its_candidates_on_the_inputs_device(material):
    _, samples, recovered = material
    bc = BtfsynthConfig(block_sizes=[8, 4], select_crop=16, holdout=2)
    options = dict(height=recovered.height, albedo=recovered.albedo, brdf=recovered.brdf, periodic=True)
    with factories_on_meta():
        (method, _), scores = btfsynth.choose_method(samples, bc, SOLVER, {**options, **btfsynth.synthesis_options(bc)})
    assert method in {key.split("/")[0] for key in scores}


def test_device_auto_is_cuda_where_torch_sees_it_else_the_cpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == resolve_device("cpu") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == resolve_device("cuda") == torch.device("cuda")


def test_to_device_moves_tensor_fields_once_and_keeps_what_is_there(material):
    recovered = material[2]
    assert to_device(recovered, "cpu") is recovered and to_device(recovered, None) is recovered
    moved = to_device(recovered, "meta")
    assert moved.height.is_meta and moved.albedo.is_meta and moved.brdf == recovered.brdf
    assert not recovered.height.is_meta


def test_device_cuda_without_a_gpu_is_refused_before_any_stage(monkeypatch, tmp_path):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    cfg = app.to_config(compose([*TINY, "device=cuda"]))
    with pytest.raises(BtfInputError, match="device"):
        checks.check_config(cfg)
    with pytest.raises(BtfInputError, match="device"):
        pipeline.run(cfg, tmp_path / "run")
    assert not (tmp_path / "run" / "metrics.json").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is here: device=cuda is valid")
def test_cli_device_cuda_without_a_gpu_is_one_message_and_exit_2(tmp_path, cli_refusal):
    assert "device" in cli_refusal("device=cuda", f"hydra.run.dir={tmp_path / 'r'}", cwd=tmp_path)


def test_device_auto_resolves_to_the_cpu_here_and_metrics_json_records_it(monkeypatch, tmp_path):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    cfg = app.to_config(compose([*TINY, "stages=[dataset]"]))
    assert cfg.device == "auto"
    metrics = pipeline.run(cfg, tmp_path)
    assert metrics["device"] == json.loads((tmp_path / "metrics.json").read_text())["device"] == "cpu"
