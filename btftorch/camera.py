"""Cameras in world coordinates and their rays (float64), for the surface caster."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .errors import BtfInputError
from .quadrics import positive_number

#: `up`'s part across the view direction (its units) below which it counts as parallel: no
#: image axis could be built from it.
_MIN_UP_ACROSS = 1e-9


@dataclass(frozen=True)
class Camera:
    """A pinhole (perspective) or orthographic camera in world coordinates.

    position, look_at, up: 3 floats each (up need only not be parallel to the view
    direction). fov: vertical field of view (radians, perspective). orthographic: parallel
    rays along the view direction over a view `width` world units wide (height from the
    image's aspect ratio).
    """

    position: tuple = (0.0, 0.0, 5.0)
    look_at: tuple = (0.0, 0.0, 0.0)
    up: tuple = (0.0, 1.0, 0.0)
    fov: float = math.radians(40.0)
    orthographic: bool = False
    width: float = 2.0

    def __post_init__(self):
        # The checks of Python numbers: on the CPU, whatever torch's default device.
        for name in ("position", "look_at", "up"):
            value = torch.as_tensor(getattr(self, name), dtype=torch.float64, device="cpu")
            if value.shape != (3,) or not torch.isfinite(value).all():
                raise BtfInputError(f"Camera: {name} must be 3 finite numbers, got {getattr(self, name)!r}")
        forward = torch.tensor(self.look_at, dtype=torch.float64, device="cpu") - torch.tensor(
            self.position, dtype=torch.float64, device="cpu"
        )
        if forward.norm() == 0:
            raise BtfInputError("Camera: look_at must differ from position")
        if (
            torch.linalg.cross(forward, torch.tensor(self.up, dtype=torch.float64, device="cpu")).norm()
            < _MIN_UP_ACROSS * forward.norm()
        ):
            raise BtfInputError("Camera: up must not be parallel to the view direction")
        if not self.orthographic and not 0 < self.fov < math.pi:
            raise BtfInputError(f"Camera: fov must be in (0, pi) radians, got {self.fov}")
        if self.orthographic:
            positive_number("Camera: width", self.width)


def check_size(size) -> tuple[int, int]:
    if len(size) != 2 or any(int(s) != s or s < 1 for s in size):
        raise BtfInputError(f"size must be (H, W) positive integers, got {size!r}")
    return int(size[0]), int(size[1])


def camera_rays(
    camera: Camera, *, size: tuple[int, int], device: torch.device | str = "cpu"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Origins and unit directions (H * W, 3) float64 of the rays through the pixel centres,
    on `device`.

    Row-major pixels, row 0 at the top of the image (along `up`), column 0 at the left.

    >>> o, d = camera_rays(Camera(position=(0.0, 0.0, 3.0), orthographic=True, width=2.0), size=(2, 2))
    >>> o[0].tolist(), d[0].tolist()
    ([-0.5, 0.5, 3.0], [0.0, 0.0, -1.0])
    """
    rows, cols = check_size(size)
    f64 = {"dtype": torch.float64, "device": device}
    pos = torch.tensor(camera.position, **f64)
    forward = F.normalize(torch.tensor(camera.look_at, **f64) - pos, dim=0)
    right = F.normalize(torch.linalg.cross(forward, torch.tensor(camera.up, **f64)), dim=0)
    up = torch.linalg.cross(right, forward)
    x = ((torch.arange(cols, **f64) + 0.5) / cols * 2 - 1)[None, :].expand(rows, cols).reshape(-1, 1)
    y = (1 - (torch.arange(rows, **f64) + 0.5) / rows * 2)[:, None].expand(rows, cols).reshape(-1, 1)
    if camera.orthographic:
        half_w = camera.width / 2
        origins = pos + x * half_w * right + y * (half_w * rows / cols) * up
        return origins, forward.expand_as(origins).clone()
    half_h = math.tan(camera.fov / 2)
    directions = F.normalize(forward + x * (half_h * cols / rows) * right + y * half_h * up, dim=-1)
    return pos.expand_as(directions).clone(), directions


def light_direction(light_dir, device: torch.device | str = "cpu") -> torch.Tensor:
    light = torch.as_tensor(light_dir, dtype=torch.float64, device=device)
    if light.shape != (3,) or not torch.isfinite(light).all() or light.norm() == 0:
        raise BtfInputError(f"light_dir must be 3 finite numbers, not all zero, got {light_dir!r}")
    return light / light.norm()
