"""The contract of docs/CONVENTIONS.md in code: frames, directions, names, formats.

Surface frame: x = image right (+column), y = image up (-row), z = surface normal.
A direction (theta, phi) has theta from +z and phi from +x toward +y;
omega(theta, phi) = (sin t cos p, sin t sin p, cos t). Light and view directions both point
away from the surface. Degrees on disk, in configs and in file names; radians in the code.
A configuration is (theta_l, phi_l, theta_v, phi_v).
"""

from __future__ import annotations

import math
import re
from dataclasses import fields, replace

import torch

MANIFEST_FORMAT = "btftorch.sampleset/1"
MANIFEST_NAME = "manifest.json"
MASK_NAME = "mask.png"
HEIGHT_NAME = "height.exr"
ALBEDO_NAME = "albedo.exr"
CONFIG_KEYS = ("theta_l", "phi_l", "theta_v", "phi_v")

#: The Bonn UBO2003 direction set: elevation (degrees) -> number of azimuths from phi = 0.
UBO81_RINGS = ((0, 1), (15, 6), (30, 12), (45, 18), (60, 20), (75, 24))

#: Boundary handling of height maps: the sample tiles unless a config says clamp.
BOUNDARIES = ("periodic", "clamp")


def direction(theta: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """Unit vector omega(theta, phi) for angles in radians; shape (..., 3)."""
    st = torch.sin(theta)
    return torch.stack((st * torch.cos(phi), st * torch.sin(phi), torch.cos(theta)), dim=-1)


def angles(omega: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(theta, phi) in radians of directions (..., 3); phi in [0, 2 pi), 0 at the pole.

    Vectors need not be unit length.
    """
    x, y, z = omega.unbind(-1)
    theta = torch.atan2(torch.hypot(x, y), z)
    phi = torch.remainder(torch.atan2(y, x), 2 * math.pi)
    phi = torch.where(torch.hypot(x, y) > 1e-12 * omega.norm(dim=-1), phi, torch.zeros_like(phi))
    return theta, phi


def format_angle(value: float) -> str:
    """Degrees as in canonical names: ``{:03g}`` when whole (``045``), all decimals otherwise."""
    value = float(value)
    if value == round(value):
        return f"{int(round(value)):03d}"
    return format(value, "03")


def canonical_name(theta_l: float, phi_l: float, theta_v: float, phi_v: float, ext: str) -> str:
    """The writer's file name ``tl{tl:03g}_pl{pl:03g}_tv{tv:03g}_pv{pv:03g}.{ext}`` (degrees)."""
    tl, pl, tv, pv = (format_angle(a) for a in (theta_l, phi_l, theta_v, phi_v))
    return f"tl{tl}_pl{pl}_tv{tv}_pv{pv}.{ext.lstrip('.')}"


_TOKEN = re.compile(r"(?:^|(?<=[_ \-]))(tl|pl|tv|pv)(\d+(?:\.\d+)?)(?=$|[_ \-])", re.IGNORECASE)
_KEY = {"tl": "theta_l", "pl": "phi_l", "tv": "theta_v", "pv": "phi_v"}


def parse_angle_name(relpath: str) -> dict[str, float] | None:
    """Angles (degrees) named by a file path relative to the sample-set folder.

    Tokens tl, pl, tv, pv followed by degrees, in any order, separated by '_', ' ' or '-',
    optionally with the view tokens in a per-view sub-folder
    (``tv030_pv030/00008 tl000 pl000 tv030 pv030.jpg``).
    Returns None when the path names no angle at all (not a sample); raises ValueError when
    a token repeats, folder and file disagree, or some angle is missing.

    >>> parse_angle_name("tv030_pv030/00008 tl000 pl000 tv030 pv030.jpg")["theta_v"]
    30.0
    """
    segments = relpath.replace("\\", "/").split("/")
    segments[-1] = re.sub(r"\.[A-Za-z0-9]+$", "", segments[-1])
    found: dict[str, float] = {}
    for segment in reversed(segments):
        in_segment: set[str] = set()
        for token, number in _TOKEN.findall(segment):
            key = _KEY[token.lower()]
            if key in in_segment:
                raise ValueError(f"'{relpath}' names {token} twice")
            in_segment.add(key)
            if key in found and abs(found[key] - float(number)) > 1e-9:
                raise ValueError(f"'{relpath}': folder and file name disagree on {token}")
            found[key] = float(number)
    if not found:
        return None
    missing = [k for k in CONFIG_KEYS if k not in found]
    if missing:
        raise ValueError(f"'{relpath}' does not name {', '.join(missing)}")
    return found


def ubo81_degrees() -> torch.Tensor:
    """The 81 UBO2003 directions as (81, 2) [theta, phi] in degrees, ring by ring."""
    rows = [(t, 360.0 * k / n) for t, n in UBO81_RINGS for k in range(n)]
    return torch.tensor(rows, dtype=torch.float64, device="cpu")


def check_config_degrees(configs: torch.Tensor, where: str) -> None:
    """Refuse configurations (N, 4) in degrees with theta outside [0, 90) or non-finite values."""
    if configs.ndim != 2 or configs.shape[1] != 4:
        raise ValueError(f"{where}: configurations must be rows of theta_l, phi_l, theta_v, phi_v")
    if not torch.isfinite(configs).all():
        raise ValueError(f"{where}: configuration angles must be finite numbers")
    thetas = configs[:, [0, 2]]
    if (thetas < 0).any() or (thetas >= 90).any():
        bad = thetas[(thetas < 0) | (thetas >= 90)][0].item()
        raise ValueError(f"{where}: theta must be in [0, 90) degrees, got {bad:g}")


def resolve_device(setting: str = "auto") -> torch.device:
    """The torch device of the `device` setting: "auto" is CUDA when torch sees a GPU, else the
    CPU; "cpu" and "cuda" are themselves (checks.check_config refuses cuda without a GPU)."""
    if setting == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(str(setting))


def to_device(value, device: torch.device | str | None):
    """A tensor, or a dataclass with its tensor fields, on `device`: moved once, where a stage
    takes its inputs. `value` itself where device is None or every tensor is there already."""
    if device is None or value is None:
        return value
    device = torch.device(device)
    if isinstance(value, torch.Tensor):
        return value.to(device)
    moved = {
        f.name: getattr(value, f.name).to(device)
        for f in fields(value)
        if isinstance(getattr(value, f.name), torch.Tensor) and getattr(value, f.name).device != device
    }
    return replace(value, **moved) if moved else value
