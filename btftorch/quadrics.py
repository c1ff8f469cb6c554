"""Quadric base surfaces: f(p) = p^T A p + b . p + c = 0, their intersections, normals and the
texture parameterisation of the parametric ones (plane, sphere, cylinder).

Frames and units as in :mod:`btftorch.surfaces`: world frame right-handed, (u, v) in world
units along the surface, tangent frame (tangent, bitangent, normal) = the x, y, z of the
surface frame of CONVENTIONS.md. The functions keep their inputs' dtype.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F

from .errors import BtfInputError

KINDS = ("general", "plane", "sphere", "cylinder")
#: Base surfaces with a closed-form parameterization and offset shell: the ones that can be
#: displaced and traced for BTF rendering.
PARAMETRIC = ("plane", "sphere", "cylinder")


@dataclass(frozen=True)
class Quadric:
    """The surface f(p) = p^T A p + b . p + c = 0 in world coordinates.

    a: A as 3 rows of 3 floats (symmetric); b: 3 floats; c: a float. f < 0 is the inside (the
    solid), so grad f = 2 A p + b points outward. `kind` names a preset (see KINDS); the
    parametric kinds (plane, sphere, cylinder) must hold their preset's coefficients for
    `radius`, since their parameterization and shell rely on it. Build them with
    :func:`plane`, :func:`sphere`, :func:`cylinder`.

    >>> sphere(2.0).c
    -4.0
    """

    a: tuple = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    b: tuple = (0.0, 0.0, 0.0)
    c: float = 0.0
    kind: str = "general"
    radius: float = 0.0

    def __post_init__(self):
        # The checks of Python numbers: on the CPU, whatever torch's default device.
        a = torch.as_tensor(self.a, dtype=torch.float64, device="cpu")
        b = torch.as_tensor(self.b, dtype=torch.float64, device="cpu")
        if a.shape != (3, 3) or b.shape != (3,):
            raise BtfInputError(f"Quadric: a must be 3 x 3 and b 3 values, got {tuple(a.shape)} and {tuple(b.shape)}")
        if not (torch.isfinite(a).all() and torch.isfinite(b).all() and math.isfinite(self.c)):
            raise BtfInputError("Quadric: coefficients must be finite")
        if not torch.equal(a, a.T):
            raise BtfInputError("Quadric: a must be symmetric")
        if self.kind not in KINDS:
            raise BtfInputError(f"Quadric: kind must be one of {KINDS}, got {self.kind!r}")
        if self.kind in PARAMETRIC and (a.tolist(), b.tolist(), float(self.c)) != _preset(self.kind, self.radius):
            raise BtfInputError(
                f"Quadric: a {self.kind} must hold the coefficients of {self.kind}(radius); use the preset functions"
            )


def _preset(kind: str, radius: float) -> tuple[list, list, float]:
    zero = [[0.0] * 3 for _ in range(3)]
    if kind == "plane":
        return zero, [0.0, 0.0, 1.0], 0.0
    r2 = float(radius) ** 2
    diag = (1.0, 1.0, 1.0) if kind == "sphere" else (1.0, 0.0, 1.0)
    return [[diag[i] if i == j else 0.0 for j in range(3)] for i in range(3)], [0.0, 0.0, 0.0], -r2


def positive_number(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise BtfInputError(f"{name} must be a positive number, got {value}")
    return value


def plane() -> Quadric:
    """The plane z = 0 (f = z): outward normal +z, u = x, v = y."""
    a, b, c = _preset("plane", 0.0)
    return Quadric(tuple(map(tuple, a)), tuple(b), c, kind="plane")


def sphere(radius: float) -> Quadric:
    """The sphere |p| = radius about the origin; poles on the y axis (see :func:`parameterize`)."""
    radius = positive_number("sphere radius", radius)
    a, b, c = _preset("sphere", radius)
    return Quadric(tuple(map(tuple, a)), tuple(b), c, kind="sphere", radius=radius)


def cylinder(radius: float) -> Quadric:
    """The infinite cylinder x^2 + z^2 = radius^2 about the y axis."""
    radius = positive_number("cylinder radius", radius)
    a, b, c = _preset("cylinder", radius)
    return Quadric(tuple(map(tuple, a)), tuple(b), c, kind="cylinder", radius=radius)


def _coefficients(q: Quadric, like: torch.Tensor):
    on = {"dtype": like.dtype, "device": like.device}
    return torch.tensor(q.a, **on), torch.tensor(q.b, **on), q.c


def _check_points(name: str, x: torch.Tensor) -> None:
    if x.ndim < 1 or x.shape[-1] != 3:
        raise BtfInputError(f"{name} must be (..., 3), got shape {tuple(x.shape)}")
    if not torch.isfinite(x).all():
        raise BtfInputError(f"{name} must be finite")


def _quadratic(q: Quadric, origin: torch.Tensor, direction: torch.Tensor):
    """f(origin + t direction) = qa t^2 + qb t + qc: the three coefficients, each (...,)."""
    a, b, c = _coefficients(q, origin)
    ad = direction @ a
    qa = (direction * ad).sum(-1)
    qb = 2 * (origin * ad).sum(-1) + direction @ b
    qc = (origin * (origin @ a)).sum(-1) + origin @ b + c
    return qa, qb, qc


def _roots(qa, qb, qc):
    """Real roots (lo, hi) of qa t^2 + qb t + qc, NaN where missing (one root: lo = hi)."""
    disc = qb * qb - 4 * qa * qc
    sq = torch.sqrt(disc.clamp_min(0))
    # Stable form: q = -(qb + sign(qb) sqrt(disc)) / 2, roots q / qa and qc / q.
    qq = -0.5 * (qb + torch.where(qb >= 0, sq, -sq))
    nan = torch.full_like(qa, math.nan)
    linear = qa == 0
    r1 = torch.where(linear, -qc / qb, qq / qa)
    r2 = torch.where(linear, -qc / qb, qc / qq)
    real = torch.where(linear, qb != 0, disc >= 0)
    lo = torch.where(real, torch.minimum(r1, r2), nan)
    hi = torch.where(real, torch.maximum(r1, r2), nan)
    return lo, hi


def intersect(quadric: Quadric, origin: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """Nearest t > 0 with origin + t direction on the surface (...,), inf on a miss.

    origin, direction: (..., 3) (direction need not be unit; t is in its lengths). Tangent
    rays count as hits; a ray lying in the surface misses.

    >>> o = torch.tensor([[0.0, 0.0, 5.0], [0.0, 3.0, 5.0]]); d = torch.tensor([[0.0, 0.0, -1.0]] * 2)
    >>> intersect(sphere(2.0), o, d)
    tensor([3., inf])
    """
    _check_points("origin", origin)
    _check_points("direction", direction)
    if (direction.abs().sum(-1) == 0).any():
        raise BtfInputError("direction must be nonzero")
    lo, hi = _roots(*_quadratic(quadric, origin, direction))
    inf = torch.full_like(lo, math.inf)
    return torch.where(lo > 0, lo, torch.where(hi > 0, hi, inf))


def inside_interval(q: Quadric, origin: torch.Tensor, direction: torch.Tensor):
    """Interval (t_in, t_out) (each (R,)) where the ray is inside the solid f < 0.

    For quadrics whose f grows without bound along every line (sphere, cylinder)
    or is linear along it (plane): one interval, possibly unbounded; t_in > t_out where empty.
    """
    qa, qb, qc = _quadratic(q, origin, direction)
    lo, hi = _roots(qa, qb, qc)
    inf = torch.full_like(qa, math.inf)
    # Linear f (qb t + qc): inside beyond the root on the side where f falls; everywhere or
    # nowhere where f is constant along the ray.
    flat_in, flat_out = torch.where(qc < 0, -inf, inf), torch.where(qc < 0, inf, -inf)
    lin_in = torch.where(qb < 0, lo, torch.where(qb > 0, -inf, flat_in))
    lin_out = torch.where(qb < 0, inf, torch.where(qb > 0, lo, flat_out))
    # Quadratic: inside between two distinct roots.
    two = hi > lo
    quad_in, quad_out = torch.where(two, lo, inf), torch.where(two, hi, -inf)
    linear = qa == 0
    return torch.where(linear, lin_in, quad_in), torch.where(linear, lin_out, quad_out)


def normal(quadric: Quadric, points: torch.Tensor) -> torch.Tensor:
    """Unit outward normals (..., 3) of the surface at points (..., 3): grad f / |grad f|.

    >>> normal(cylinder(1.0), torch.tensor([[0.0, 5.0, 1.0]]))
    tensor([[0., 0., 1.]])
    """
    _check_points("points", points)
    a, b, _ = _coefficients(quadric, points)
    return F.normalize(2 * points @ a + b, dim=-1)


class SurfaceFrame(NamedTuple):
    """Texture coordinates u, v (...,) in world units and the tangent frame, each (..., 3).

    tangent = d p / d u, bitangent = d p / d v (directions), normal = tangent x bitangent,
    outward: the x, y, z of the surface frame of CONVENTIONS.md.
    """

    u: torch.Tensor
    v: torch.Tensor
    tangent: torch.Tensor
    bitangent: torch.Tensor
    normal: torch.Tensor


def parameterize(quadric: Quadric, points: torch.Tensor) -> SurfaceFrame:
    """Texture coordinates and tangent frame of the parametric base surfaces at points (..., 3).

    Points off the surface map to their foot along the surface normal lines (plane: straight
    down; sphere: toward the centre; cylinder: toward the axis).

    * plane: (u, v) = (x, y); frame +x, +y, +z everywhere.
    * sphere: longitude lon = atan2(x, z) (0 on the +z side, growing toward +x) and latitude
      lat = atan2(y, hypot(x, z)) (poles on the y axis); (u, v) = radius * (lon, lat). The
      seam is the half-meridian at lon = +-pi (the -z side), where u jumps by 2 pi radius; the
      table is continuous across it only when 2 pi radius * scale is a multiple of its width.
      u is arc length only on the equator: a parallel at latitude lat is cos(lat) times
      shorter, so the table shrinks across toward the poles, where every u meets in one point
      (the frame there uses lon = 0 at the exact pole: tangent +x).
    * cylinder: angle a = atan2(x, z), (u, v) = (radius * a, y): arc length and axis
      coordinate, exact everywhere; seam at a = +-pi (the -z side), no poles.

    >>> f = parameterize(sphere(2.0), torch.tensor([[0.0, 0.0, 2.0], [2.0, 0.0, 0.0]]))
    >>> f.u, f.v
    (tensor([0.0000, 3.1416]), tensor([0., 0.]))
    >>> [round(x, 6) + 0.0 for x in f.tangent[1].tolist()], [round(x, 6) + 0.0 for x in f.normal[1].tolist()]
    ([0.0, 0.0, -1.0], [1.0, 0.0, 0.0])
    """
    _check_points("points", points)
    x, y, z = points.unbind(-1)
    if quadric.kind == "plane":
        one, zero = torch.ones_like(x), torch.zeros_like(x)
        return SurfaceFrame(
            x,
            y,
            torch.stack((one, zero, zero), -1),
            torch.stack((zero, one, zero), -1),
            torch.stack((zero, zero, one), -1),
        )
    if quadric.kind not in PARAMETRIC:
        raise BtfInputError(
            f"quadric: parameterize supports the {', '.join(PARAMETRIC)} quadrics, got {quadric.kind!r}"
        )
    r = quadric.radius
    lon = torch.atan2(x, z)
    sin_a, cos_a = torch.sin(lon), torch.cos(lon)
    zero = torch.zeros_like(x)
    tangent = torch.stack((cos_a, zero, -sin_a), -1)
    if quadric.kind == "cylinder":
        n = torch.stack((sin_a, zero, cos_a), -1)
        return SurfaceFrame(r * lon, y, tangent, torch.stack((zero, torch.ones_like(x), zero), -1), n)
    rho = torch.hypot(x, z)
    lat = torch.atan2(y, rho)
    n = torch.stack((torch.cos(lat) * sin_a, torch.sin(lat), torch.cos(lat) * cos_a), -1)
    return SurfaceFrame(r * lon, r * lat, tangent, torch.linalg.cross(n, tangent), n)


def offset_surface(quadric: Quadric, distance: float) -> Quadric:
    """The base surface moved `distance` outward along its normal (same kind)."""
    if quadric.kind == "plane":
        return Quadric(quadric.a, quadric.b, quadric.c - distance, kind="general")
    return Quadric(quadric.a, quadric.b, -((quadric.radius + distance) ** 2), kind="general")
