"""Pictures for people (btftorch.viz): what each one shows, read back from the PNG and from its figure."""

from __future__ import annotations

import pytest
import torch

from btftorch import hfs, viz
from btftorch.hfs_solver import HfsResult
from btftorch.io import linear_to_srgb, read_image

DPI = 110


def png_size(path) -> tuple[int, int]:
    """(height, width) pixels of a PNG."""
    return tuple(read_image(path, srgb=False).shape[-2:])


def assert_size(path, width_in: float, height_in: float) -> None:
    """The PNG is the figure size at DPI (matplotlib truncates a fraction of a pixel)."""
    height, width = png_size(path)
    assert abs(width - width_in * DPI) <= 1 and abs(height - height_in * DPI) <= 1


def maps(fig) -> list:
    """The axes of a figure that show a picture or a map."""
    return [ax for ax in fig.axes if ax.images]


def sheet_labels(fig) -> list[tuple[str, float, float]]:
    """A contact sheet's panel labels: (text, x, y) in the pixels of its one picture, in drawing order."""
    (ax,) = maps(fig)
    return [(t.get_text(), *t.get_position()) for t in ax.texts]


def colorbars(fig) -> list:
    """The colorbars of a figure, in drawing order."""
    bars = [im.colorbar for ax in fig.axes for im in ax.images if im.colorbar is not None]
    assert len(fig.axes) == len(maps(fig)) + len(bars)  # every other axes is a colorbar's
    return bars


def test_display_encodes_linear_values_as_srgb_and_spreads_gray_over_three_channels():
    gray = torch.full((1, 2, 3), 0.5)
    shown = viz.display(gray)
    assert shown.shape == (2, 3, 3)
    assert torch.allclose(shown, torch.full((2, 3, 3), 0.7353569), atol=1e-6)  # sRGB of linear 0.5
    colour = torch.tensor([2.0, -1.0, 0.25]).reshape(3, 1, 1).expand(3, 2, 2)
    assert torch.allclose(viz.display(colour)[0, 0], linear_to_srgb(torch.tensor([1.0, 0.0, 0.25])))


@pytest.mark.parametrize("count, columns", [(5, 5), (20, 8)])
def test_contact_sheet_lays_out_labelled_images_on_a_grid_with_the_key_as_caption(tmp_path, count, columns):
    images = torch.rand(count, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    configs = torch.tensor([[45.0, 10.0 * i, 30.0, 0.0] for i in range(count)])
    fig = viz.contact_sheet(tmp_path / "sheet.png", images, configs, title="samples")
    rows = -(-count // columns)
    assert_size(tmp_path / "sheet.png", 1.7 * columns, 1.95 * rows + 0.6)
    assert fig.get_supxlabel() == viz.SHEET_KEY
    assert "light theta/phi" in viz.SHEET_KEY and "view theta/phi" in viz.SHEET_KEY and "degrees" in viz.SHEET_KEY
    labels = sheet_labels(fig)
    assert [text for text, _, _ in labels] == [f"L 45/{10 * i}  V 30/0" for i in range(count)]
    # row by row: `columns` places across, each label above its own 16 x 16 tile
    xs, ys = sorted({x for _, x, _ in labels}), sorted({y for _, _, y in labels})
    assert len(xs) == columns and len(ys) == rows
    assert all(b - a > 16 for a, b in zip(xs, xs[1:])) and all(b - a > 16 for a, b in zip(ys, ys[1:]))
    shown = maps(fig)[0].images[0].get_array()
    assert shown.shape[:2] == (rows * (16 + 3), columns * (16 + 1) - 1)  # 3 rows of label band, 1 column of gap
    assert colorbars(fig) == []  # pictures, not maps: no scale to read


def test_sheet_label_rounds_to_whole_degrees_and_names_light_before_view():
    assert viz.sheet_label(torch.tensor([74.4, 80.6, 59.5, 146.2])) == "L 74/81  V 60/146"


def test_contact_sheet_shows_at_most_max_images_spread_over_the_set(tmp_path):
    images = torch.zeros(100, 1, 8, 8)
    images[0], images[-1] = 1.0, 1.0  # the first and the last are white
    configs = torch.zeros(100, 4)
    configs[:, 0] = torch.arange(100.0)
    fig = viz.contact_sheet(tmp_path / "sheet.png", images, configs, max_images=2, columns=2)
    assert [text for text, _, _ in sheet_labels(fig)] == ["L 0/0  V 0/0", "L 99/0  V 0/0"]
    picture = read_image(tmp_path / "sheet.png", srgb=False)[:3]
    half = picture.shape[-1] // 2
    # both panels white: the two shown are the first and the last, not the first two
    for panel in (picture[..., :half], picture[..., half:]):
        assert (panel.mean(0) > 0.99).float().mean() > 0.2


def test_map_sheet_draws_every_map_on_the_given_scale_with_one_labelled_colorbar(tmp_path):
    weights = torch.ones(6, 8, 8)
    weights[1] = 0.25
    configs = torch.tensor([[30.0, 20.0 * i, 0.0, 0.0] for i in range(6)])
    fig = viz.map_sheet(
        tmp_path / "weights.png", weights, configs, label=viz.WEIGHT_LABEL, vmin=0.0, vmax=1.0, columns=3
    )
    assert_size(tmp_path / "weights.png", 1.7 * 3 + 0.8, 1.95 * 2 + 0.6)
    (bar,) = colorbars(fig)
    assert bar.ax.get_ylabel() == "weight (0-1)"
    (shown,) = maps(fig)[0].images
    assert shown.get_clim() == (0.0, 1.0)  # not stretched to the maps' range
    values = torch.as_tensor(shown.get_array().filled(float("nan")))
    assert sorted(values[~values.isnan()].unique().tolist()) == [0.25, 1.0]  # the maps as they are; blank between
    assert (values == 0.25).sum() == 64 and (values == 1.0).sum() == 5 * 64
    assert fig.get_supxlabel() == viz.SHEET_KEY and sheet_labels(fig)[1][0] == "L 30/20  V 0/0"


def test_height_panels_share_one_height_scale_with_a_colorbar_in_texels(tmp_path):
    fig = viz.height_panels(tmp_path / "h.png", [torch.zeros(8, 8), torch.ones(16, 8)], ["a", "b"], title="t")
    assert_size(tmp_path / "h.png", 3.2 * 2 + 0.9, 3.6)
    (bar,) = colorbars(fig)
    assert bar.ax.get_ylabel() == "height (texels)"
    assert [ax.images[0].get_clim() for ax in maps(fig)] == [(0.0, 1.0)] * 2
    assert [ax.get_title() for ax in maps(fig)] == ["a (8x8)", "b (16x8)"]


def test_scene_panels_show_the_difference_as_a_map_in_linear_radiance(tmp_path):
    picture = torch.rand(3, 32, 32, generator=torch.Generator().manual_seed(1))
    other = picture.clone()
    other[:, :4] += 0.3  # a bright band: 0.3 brighter in every channel
    fig = viz.scene_panels(
        tmp_path / "scenes.png", [("plane", picture, picture), ("sphere", picture, other)], title="same"
    )
    assert_size(tmp_path / "scenes.png", 9.8, 3 * 2)
    bars = colorbars(fig)
    assert [bar.ax.get_ylabel() for bar in bars] == [viz.DIFFERENCE_LABEL] * 2
    assert "linear radiance" in viz.DIFFERENCE_LABEL
    same, band = (maps(fig)[2].images[0].get_array(), maps(fig)[5].images[0].get_array())
    assert same.max() == 0 and maps(fig)[2].get_title() == "plane: RMS |difference| over channels, max 0"
    assert abs(band.max() - 0.3) < 1e-5 and band[4:].max() == 0  # RMS over channels, not x 4
    assert bars[1].mappable.get_clim() == pytest.approx((0.0, 0.3), abs=1e-5)


def test_height_picture_has_a_colorbar_in_texels_and_blanks_outside_the_mask(tmp_path):
    height = torch.arange(64.0).reshape(8, 8)
    mask = torch.ones(8, 8, dtype=torch.bool)
    mask[0] = False
    fig = viz.height_picture(tmp_path / "height.png", height, mask=mask)
    assert_size(tmp_path / "height.png", 5.2, 4.4 + 0.6)
    (bar,) = colorbars(fig)
    assert bar.ax.get_ylabel() == "height (texels)"
    assert bar.mappable.get_clim() == (8.0, 63.0)  # the masked row does not set the range


def test_normals_picture_has_an_error_colorbar_in_degrees(tmp_path):
    truth = torch.zeros(3, 8, 16)
    truth[2] = 1.0
    tilted = torch.tensor([0.0, 0.5**0.5, 0.5**0.5]).reshape(3, 1, 1).expand(3, 8, 16)
    fig = viz.normals_picture(tmp_path / "normals.png", tilted, truth)
    assert_size(tmp_path / "normals.png", 12, 4 * 8 / 16 + 0.8)
    (bar,) = colorbars(fig)
    assert bar.ax.get_ylabel() == "angular error (degrees)"
    assert maps(fig)[2].get_title() == "error: mean 45.00 deg"


def test_height_error_picture_compares_heights_up_to_a_constant(tmp_path):
    truth = torch.randn(12, 12, generator=torch.Generator().manual_seed(2))
    ramp = torch.linspace(-1, 1, 12).expand(12, 12)
    fig = viz.height_error_picture(tmp_path / "height_error.png", truth + 5.0 + 0.1 * ramp, truth)
    assert_size(tmp_path / "height_error.png", 13, 4 + 0.8)
    assert len(maps(fig)) == 3
    bars = colorbars(fig)
    assert [bar.ax.get_ylabel() for bar in bars] == ["height less its mean (texels)", "recovered - truth (texels)"]
    truth_ax, recovered_ax, error_ax = maps(fig)
    assert truth_ax.images[0].get_clim() == recovered_ax.images[0].get_clim()  # one scale for the two heights
    low, high = error_ax.images[0].get_clim()
    assert low == -high == pytest.approx(-0.1, abs=1e-6)  # the offset of 5 is not an error; the ramp is
    rmse = (0.1 * ramp).square().mean().sqrt().item()
    assert error_ax.get_title() == f"error: RMSE {rmse:.3g} texels"


def test_hfs_write_outputs_draws_weights_and_residuals_with_colorbars_and_the_height_error(tmp_path, monkeypatch):
    drawn = {}

    def keep(name, draw):
        def wrapped(path, *args, **kwargs):
            drawn[path.name] = draw(path, *args, **kwargs)
            return drawn[path.name]

        monkeypatch.setattr(hfs, name, wrapped)

    for name in ("map_sheet", "height_error_picture"):
        keep(name, getattr(viz, name))
    height = torch.randn(8, 8, generator=torch.Generator().manual_seed(3))
    result = HfsResult(
        height=height - height.mean(),
        albedo=torch.full((1, 8, 8), 0.5),
        weights=torch.rand(3, 8, 8),
        residual=torch.full((3, 8, 8), 0.02),
    )
    configs = torch.tensor([[30.0, 0.0, 0.0, 0.0], [30.0, 120.0, 0.0, 0.0], [30.0, 240.0, 0.0, 0.0]])
    hfs.write_outputs(tmp_path, result, configs, contact_max=8, truth_height=height + 1.0)
    labels = {name: [bar.ax.get_ylabel() for bar in colorbars(fig)] for name, fig in drawn.items()}
    assert labels["weights.png"] == [viz.WEIGHT_LABEL]
    assert labels["residual.png"] == [viz.RESIDUAL_LABEL] and "linear radiance" in viz.RESIDUAL_LABEL
    assert colorbars(drawn["residual.png"])[0].mappable.get_clim() == pytest.approx((0.0, 0.02))
    assert float(maps(drawn["height_error.png"])[2].get_title().split()[2]) < 1e-6  # truth is the height + 1
    assert all(png_size(tmp_path / name)[0] > 100 for name in drawn)
