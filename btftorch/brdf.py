"""The material's reflectance: Lambert plus an isotropic GGX lobe, shared by every renderer
(heightfield, surfaces) and fitted by height from shading."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

#: Roughness below this is taken as this: the GGX distribution of alpha = 0 is a delta.
MIN_ROUGHNESS = 1e-3
#: Cosines are clamped to at least this where they divide (grazing directions).
MIN_COSINE = 1e-6


@dataclass(frozen=True)
class Brdf:
    """Lambert plus an isotropic GGX lobe (Smith shadowing, no Fresnel).

    value = cos(theta_i) * (albedo + specular * pi * D * G / (4 cos(theta_i) cos(theta_o))),
    so a white Lambertian texel facing the light is 1.0 and `specular` is on the same scale.
    """

    specular: float = 0.0
    roughness: float = 0.3


def ggx_lobe(cos_i: torch.Tensor, cos_o: torch.Tensor, cos_h: torch.Tensor, roughness: float) -> torch.Tensor:
    """The specular term of :class:`Brdf` per unit `specular`: pi D G / (4 cos_o), 0 where cos_i <= 0.

    Cosines of the normal with the light, view and half vectors (any matching shapes).
    Multiplied by `specular` and added to albedo * cos_i, it is the rendered radiance.
    """
    alpha2 = max(roughness, MIN_ROUGHNESS) ** 2
    cos_o = cos_o.clamp_min(MIN_COSINE)
    d = alpha2 / (math.pi * (cos_h.clamp_min(0).square() * (alpha2 - 1) + 1).square())

    def smith(c):
        c = c.clamp_min(MIN_COSINE)
        return 2 * c / (c + torch.sqrt(alpha2 + (1 - alpha2) * c.square()))

    lobe = math.pi * d * smith(cos_i) * smith(cos_o) / (4 * cos_o)
    return torch.where(cos_i > 0, lobe, torch.zeros_like(lobe))


def radiance(
    normal: torch.Tensor,
    albedo: torch.Tensor,
    omega_l: torch.Tensor,
    omega_v: torch.Tensor,
    brdf: Brdf,
    shadowed: torch.Tensor | None = None,
) -> torch.Tensor:
    """Radiance (..., C) under a white light of unit strength of texels with unit normals
    (..., 3) (:func:`btftorch.heightfield.slope_normal` of a marcher's hit) and albedo (..., C).

    omega_l, omega_v (..., 3) broadcast against the normals: unit light and view directions.
    shadowed (...,) bool or None: points in cast shadow, which get no light.
    """
    cos_i = (normal * omega_l).sum(-1)
    value = albedo * cos_i.clamp_min(0)[..., None]
    if brdf.specular > 0:
        half = F.normalize(omega_l + omega_v, dim=-1)
        lobe = ggx_lobe(cos_i, (normal * omega_v).sum(-1), (normal * half).sum(-1), brdf.roughness)
        value = value + brdf.specular * lobe[..., None]
    return value if shadowed is None else value * (~shadowed)[..., None]
