"""Configuration sets: the (light, view) directions a stage works at, in degrees (N, 4) rows
of theta_l, phi_l, theta_v, phi_v as in docs/CONVENTIONS.md.

The ``configs`` specification (:func:`parse_configs`) names a set wherever a stage needs one:
the UBO2003 81 x 81 set (:func:`ubo81_configs`), a subset of it spread over lights and views
(:func:`ubo81_subset`), or a JSON or CSV file. The sparse capture configurations of a
synthetic dataset (:func:`sample_configs`: random, RTI-like, or drawn from the UBO set) and
their calibration error (:func:`perturb_lights`) are made here too. Sets are made on the
CPU, whatever torch's default device (from Python numbers and seeded CPU generators: a seed
makes the same set everywhere); a stage moves them to its device.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import torch

from .conventions import CONFIG_KEYS, angles, check_config_degrees, ubo81_degrees
from .errors import BtfInputError
from .geometry import all_pairs, config_directions

__all__ = [
    "UBO81_DIRECTIONS",
    "UBO81_CONFIGS",
    "ubo81_configs",
    "ubo81_subset",
    "parse_configs",
    "random_configs",
    "perturb_lights",
    "sample_configs",
]

#: Directions of the UBO2003 set, the views and the lights alike.
UBO81_DIRECTIONS = 81
#: Its configurations: every view with every light, view-major.
UBO81_CONFIGS = UBO81_DIRECTIONS**2
#: Highest elevation (degrees from the normal) of a perturbed light: it stays above the horizon.
_MAX_PERTURBED_THETA_DEG = 89.0


def ubo81_configs() -> torch.Tensor:
    """The full UBO2003 set: 81 views x 81 lights, (6561, 4) degrees, view-major."""
    d = ubo81_degrees()
    return all_pairs(d, d)


def _covers(index: torch.Tensor) -> bool:
    """Whether indices into the view-major 81 x 81 set are distinct and name min(n, 81)
    distinct views and as many distinct lights."""
    wanted = min(len(index), UBO81_DIRECTIONS)
    views, lights = index // UBO81_DIRECTIONS, index % UBO81_DIRECTIONS
    return len(index.unique()) == len(index) and len(views.unique()) >= wanted and len(lights.unique()) >= wanted


def ubo81_subset(stride: int) -> torch.Tensor:
    """Indices of ceil(6561 / stride) configurations of the view-major 81 x 81 set, spread over
    lights and views alike: every stride-th where stride is prime to 3 (then i * stride mod 81
    walks through every light); otherwise every (stride +- 1)-th modulo 6561, the step next to
    stride that covers them (every stride-th of a multiple of 3 would see only 81 / gcd lights:
    27 gives 3 lights x 81 views).

    >>> index = ubo81_subset(27)
    >>> len(index), len((index % 81).unique()), len((index // 81).unique())
    (243, 81, 81)
    """
    count = -(-UBO81_CONFIGS // stride)
    if stride % 3:  # 81 = 3^4: a stride prime to 3 is prime to 81
        return torch.arange(0, UBO81_CONFIGS, stride, device="cpu")
    for step in (stride + 1, stride - 1):
        index = (torch.arange(count, device="cpu") * step) % UBO81_CONFIGS
        if step > 0 and _covers(index):
            return index
    raise AssertionError(f"no spread step next to {stride}")  # every stride up to 6561 has one (tests)


def parse_configs(spec: str, *, key: str = "configs") -> torch.Tensor:
    """Configurations (N, 4) in degrees named by `spec`.

    - ``ubo81``: all 81 x 81 UBO2003 configurations (view-major);
    - ``ubo81:K``: ceil(6561 / K) of those, spread over lights and views (:func:`ubo81_subset`);
    - a path to a JSON file (a list of rows, or of objects with theta_l, phi_l, theta_v,
      phi_v) or a CSV file (a header naming those columns, or four bare columns).
    Errors name `key` (the config key the spec came from) and what is wrong.

    >>> parse_configs("ubo81:81").shape
    torch.Size([81, 4])
    """
    spec = str(spec).strip()
    name, _, arg = spec.partition(":")
    if name == "ubo81":
        configs = ubo81_configs()
        if arg:
            try:
                stride = int(arg)
            except ValueError:
                stride = 0
            if stride < 1:
                raise BtfInputError(f"{key}: '{spec}': the stride after 'ubo81:' must be a positive integer")
            configs = configs[ubo81_subset(stride)]
        return configs
    path = Path(spec)
    if not path.suffix:
        raise BtfInputError(f"{key}: '{spec}' is neither a direction set (ubo81, ubo81:K) nor a .json/.csv file")
    if not path.is_file():
        raise BtfInputError(f"{key}: configuration file '{spec}' does not exist")
    rows = _read_config_rows(path, key)
    configs = torch.tensor(rows, dtype=torch.float64, device="cpu")
    try:
        check_config_degrees(configs, f"{key}: {path}")
    except ValueError as err:
        raise BtfInputError(str(err)) from None
    return configs


def _read_config_rows(path: Path, key: str) -> list[list[float]]:
    """The rows of a configuration file; a bad row is named by its number (the line, in a CSV)."""
    expected = "rows of theta_l, phi_l, theta_v, phi_v (degrees)"

    def bad(where: str, problem: str) -> BtfInputError:
        return BtfInputError(f"{key}: '{path}', {where}: {problem}; it must hold {expected}")

    numbered = []  # (where, the row's four values as written)
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(path.read_text())
            if isinstance(data, dict):
                data = data.get("configs", data.get("samples"))
            if not isinstance(data, list) or not data:
                raise ValueError("expected a non-empty list of configurations")
            for i, row in enumerate(data, start=1):
                if isinstance(row, dict):
                    missing = [k for k in CONFIG_KEYS if k not in row]
                    if missing:
                        raise bad(f"row {i}", f"{row!r} has no {', '.join(missing)}")
                    row = [row[k] for k in CONFIG_KEYS]
                numbered.append((f"row {i}", row))
        elif path.suffix.lower() == ".csv":
            with path.open(newline="") as f:
                reader = csv.reader(f)
                lines = [(reader.line_num, row) for row in reader if row and not row[0].lstrip().startswith("#")]
            header = [c.strip() for c in lines[0][1]] if lines else []
            if all(k in header for k in CONFIG_KEYS):
                for number, row in lines[1:]:
                    if len(row) != len(header):
                        raise bad(
                            f"line {number}",
                            f"{row!r} has {len(row)} values for the {len(header)} columns of the header",
                        )
                    numbered.append((f"line {number}", [row[header.index(k)] for k in CONFIG_KEYS]))
            else:
                numbered = [(f"line {number}", row) for number, row in lines]
        else:
            raise ValueError("configuration files are .json or .csv")
    except BtfInputError:
        raise
    except (ValueError, TypeError) as err:
        raise BtfInputError(f"{key}: cannot read configurations from '{path}': {err}") from None
    if not numbered:
        raise BtfInputError(f"{key}: '{path}' must hold {expected}")
    rows = []
    for where, row in numbered:
        try:
            values = [float(x) for x in row]
        except (ValueError, TypeError):
            raise bad(where, f"{row!r} is not numbers") from None
        if len(values) != 4:
            raise bad(where, f"{row!r} has {len(values)} values, not 4")
        rows.append(values)
    return rows


def random_configs(
    count: int, *, seed: int, max_theta_l: float = 75.0, max_theta_v: float = 60.0, fixed_view: bool = False
) -> torch.Tensor:
    """`count` configurations (degrees), directions uniform on the hemisphere's cap.

    Uniform in solid angle up to the given elevations (degrees); with `fixed_view` every view
    is theta_v = 0 (an RTI-like capture).
    """
    gen = torch.Generator().manual_seed(seed)

    def cap(n, max_theta):
        cos_min = math.cos(math.radians(max_theta))
        cos_t = 1 - torch.rand(n, generator=gen, dtype=torch.float64, device=gen.device) * (1 - cos_min)
        return torch.rad2deg(torch.acos(cos_t)), torch.rand(
            n, generator=gen, dtype=torch.float64, device=gen.device
        ) * 360

    tl, pl = cap(count, max_theta_l)
    tv, pv = cap(count, max_theta_v)
    if fixed_view:
        tv, pv = torch.zeros_like(tv), torch.zeros_like(pv)
    return torch.stack((tl, pl, tv, pv), dim=1)


def perturb_lights(configs: torch.Tensor, degrees: float, *, seed: int) -> torch.Tensor:
    """Configurations (N, 4) radians with each light rotated by `degrees` about a random axis
    perpendicular to it (seeded), kept above 89 deg from the normal: a calibration error.

    >>> c = torch.tensor([[0.5, 1.0, 0.2, 0.0]], dtype=torch.float64)
    >>> bool(torch.equal(perturb_lights(c, 0.0, seed=0), c))
    True
    >>> light = lambda x: config_directions(x)[0]
    >>> round(math.degrees(float(torch.arccos((light(c) * light(perturb_lights(c, 3.0, seed=1))).sum()))), 6)
    3.0
    """
    if degrees == 0:
        return configs
    g = torch.Generator().manual_seed(seed)
    light, _ = config_directions(configs.double())
    # drawn on the CPU, where the generator is: a seed perturbs alike on every device
    noise = torch.randn(light.shape, generator=g, dtype=torch.float64, device=g.device).to(light.device)
    axis = torch.linalg.cross(light, noise)
    axis = axis / axis.norm(dim=1, keepdim=True)
    a = math.radians(degrees)
    rotated = light * math.cos(a) + torch.linalg.cross(axis, light) * math.sin(a)  # axis is perpendicular
    rotated[:, 2] = rotated[:, 2].clamp_min(math.cos(math.radians(_MAX_PERTURBED_THETA_DEG)))
    theta, phi = angles(rotated)
    out = configs.clone()
    out[:, 0], out[:, 1] = theta.to(configs.dtype), phi.to(configs.dtype)
    return out


def sample_configs(
    kind: str, count: int, *, seed: int, max_theta_l: float, max_theta_v: float, key: str = "dataset.samples"
) -> torch.Tensor:
    """The sparse capture configurations (count, 4) in degrees of a sampling `kind`.

    random: uniform directions; rti: lights uniform, view fixed at the normal; ubo81: a
    seeded random subset of the 81 x 81 UBO2003 configurations within the elevation limits.
    """
    if count < 1:
        raise BtfInputError(f"{key}.count must be at least 1, got {count}")
    if kind in ("random", "rti"):
        return random_configs(
            count, seed=seed, max_theta_l=max_theta_l, max_theta_v=max_theta_v, fixed_view=kind == "rti"
        )
    if kind == "ubo81":
        full = ubo81_configs()
        full = full[(full[:, 0] <= max_theta_l) & (full[:, 2] <= max_theta_v)]
        if count > len(full):
            raise BtfInputError(f"{key}.count={count} exceeds the {len(full)} ubo81 configurations in range")
        pick = torch.randperm(len(full), generator=torch.Generator().manual_seed(seed), device="cpu")[:count]
        return full[pick.sort().values]
    raise BtfInputError(f"{key}.kind must be one of random, rti, ubo81; got '{kind}'")


# ----------------------------------------------------------------------------- held-out samples


def auto_holdout(holdout: int, samples: int, *, capture: str = "tile") -> int:
    """How many of `samples` method auto holds out: btfsynth.holdout, never more than leaves
    the solver its 3, and on an object capture at most a quarter of them (at least 1).

    Measured: on the RTI captures from 8 lights, holding out 4 fitted the per-pixel normals
    to 4 lights and picked the render over the transfer, which predicts the other lights
    2.8 dB (item6) better; holding out 2 picks the transfer. On a 6-sample synthetic tile
    (the regression subset) holding out 1 picked a method 2.9 dB worse than holding out 3:
    one held-out sample is too few to choose by, so tiles keep the larger share.

    >>> auto_holdout(4, 24), auto_holdout(4, 6), auto_holdout(4, 8, capture="object")
    (4, 3, 2)
    """
    if capture == "object":
        return max(1, min(holdout, samples // 4, samples - 3))
    return max(1, min(holdout, samples - 3))


def holdout_split(configs: torch.Tensor, count: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(kept, held out) indices of N samples (N, 4): `count` (at most N - 2) held out, evenly
    spread over the list, for choosing a method by how well it predicts them.

    >>> holdout_split(torch.zeros(6, 4), 2)
    (tensor([1, 2, 3, 4]), tensor([0, 5]))
    """
    n = len(configs)
    if n < 3 or count < 1:
        raise BtfInputError(f"btfsynth.method=auto needs at least 3 samples and holdout >= 1, got {n} and {count}")
    held = torch.linspace(0, n - 1, min(count, n - 2), device=configs.device).round().long().unique()
    keep = torch.ones(n, dtype=torch.bool, device=configs.device)
    keep[held] = False
    return keep.nonzero().squeeze(1), held
