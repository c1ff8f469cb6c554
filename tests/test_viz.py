"""Pictures for people (btftorch.viz): what each one shows, read back from the PNG."""

from __future__ import annotations

import pytest
import torch

from btftorch import viz
from btftorch.io import linear_to_srgb, read_image


def test_display_encodes_linear_values_as_srgb_and_spreads_gray_over_three_channels():
    gray = torch.full((1, 2, 3), 0.5)
    shown = viz.display(gray)
    assert shown.shape == (2, 3, 3)
    assert torch.allclose(shown, torch.full((2, 3, 3), 0.7353569), atol=1e-6)  # sRGB of linear 0.5
    colour = torch.tensor([2.0, -1.0, 0.25]).reshape(3, 1, 1).expand(3, 2, 2)
    assert torch.allclose(viz.display(colour)[0, 0], linear_to_srgb(torch.tensor([1.0, 0.0, 0.25])))


@pytest.mark.parametrize("count, columns", [(5, 5), (20, 8)])
def test_contact_sheet_lays_out_the_images_on_a_grid_of_the_figure_size(tmp_path, count, columns):
    images = torch.rand(count, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    configs = torch.tensor([[45.0, 10.0 * i, 30.0, 0.0] for i in range(count)])
    viz.contact_sheet(tmp_path / "sheet.png", images, configs, title="samples")
    picture = read_image(tmp_path / "sheet.png", srgb=False)
    rows = -(-count // columns)
    # figsize (1.7 columns, 1.95 rows + 0.4) inches at 110 dpi (matplotlib truncates)
    assert abs(picture.shape[-1] - 1.7 * columns * 110) <= 1
    assert abs(picture.shape[-2] - (1.95 * rows + 0.4) * 110) <= 1


def test_contact_sheet_shows_at_most_max_images_spread_over_the_set(tmp_path):
    images = torch.zeros(100, 1, 8, 8)
    images[0], images[-1] = 1.0, 1.0  # the first and the last are white
    configs = torch.zeros(100, 4)
    viz.contact_sheet(tmp_path / "sheet.png", images, configs, max_images=2, columns=2)
    picture = read_image(tmp_path / "sheet.png", srgb=False)[:3]
    half = picture.shape[-1] // 2
    # both panels white: the two shown are the first and the last, not the first two
    for panel in (picture[..., :half], picture[..., half:]):
        assert (panel.mean(0) > 0.99).float().mean() > 0.2


def test_scene_panels_difference_of_identical_pictures_is_black(tmp_path):
    picture = torch.rand(3, 32, 32, generator=torch.Generator().manual_seed(1))
    viz.scene_panels(tmp_path / "scenes.png", [("plane", picture, picture)], title="same")
    shown = read_image(tmp_path / "scenes.png", srgb=False)[:3]
    third = shown.shape[-1] // 3
    difference = shown[:, shown.shape[-2] // 4 : -shown.shape[-2] // 4, 2 * third + third // 4 : 3 * third - third // 4]
    assert (difference.mean(0) < 0.02).float().mean() > 0.5  # the black difference image, not the white page


def test_energy_plot_and_height_panels_write_pictures_even_for_an_exact_fit(tmp_path):
    rows = [{"level": 0, "stage": s, "iteration": i, "energy": 0.0} for s in range(2) for i in range(3)]
    viz.energy_plot(tmp_path / "energy.png", rows)  # energy 0 everywhere: no log scale
    assert read_image(tmp_path / "energy.png").shape[0] >= 3
    viz.height_panels(tmp_path / "h.png", [torch.zeros(8, 8), torch.ones(16, 8)], ["a", "b"])
    assert read_image(tmp_path / "h.png").shape[-1] == round(3.2 * 2 * 110)
