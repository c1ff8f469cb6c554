"""The material's reflectance: Lambert plus an isotropic GGX lobe, optionally under a clear
dielectric coat (Fresnel), shared by every renderer (heightfield, surfaces) and fitted by
height from shading."""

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
    """Lambert plus an isotropic GGX lobe (Smith shadowing), under a clear coat or not.

    value = cos(theta_i) * (albedo + specular * pi * D * G / (4 cos(theta_i) cos(theta_o))),
    so a white Lambertian texel facing the light is 1.0 and `specular` is on the same scale.

    coating: 0 (none, the value above) or the index of refraction of a smooth dielectric coat
    over the diffuse layer, as in plastics, paints and varnishes (Mitsuba's roughplastic): the
    light that enters and leaves the coat is what Fresnel transmits, and the lobe reflects
    what Fresnel reflects at its microfacets, both relative to normal incidence
    (:func:`coating_factors`), so that albedo and specular keep their meaning at normal
    incidence while grazing views and lights darken the diffuse part and brighten the lobe.
    """

    specular: float = 0.0
    roughness: float = 0.3
    coating: float = 0.0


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


def fresnel_dielectric(cos: torch.Tensor, ior: float) -> torch.Tensor:
    """Unpolarised Fresnel reflectance of a smooth dielectric of index `ior` > 1, seen from
    outside (air), at incidence cosines `cos` (clamped to [MIN_COSINE, 1]).

    >>> round(fresnel_dielectric(torch.tensor(1.0), 1.5).item(), 4)  # ((1.5 - 1) / (1.5 + 1))^2
    0.04
    """
    c = cos.clamp(MIN_COSINE, 1)
    cos_t = torch.sqrt(1 - (1 - c.square()) / ior**2)
    s_pol = (c - ior * cos_t) / (c + ior * cos_t)
    p_pol = (ior * c - cos_t) / (ior * c + cos_t)
    return 0.5 * (s_pol.square() + p_pol.square())


def coating_factors(
    cos_i: torch.Tensor, cos_o: torch.Tensor, cos_lh: torch.Tensor, coating: float
) -> tuple[torch.Tensor | float, torch.Tensor | float]:
    """What a clear coat of index `coating` (:class:`Brdf`) multiplies the diffuse term and the
    lobe by, at the cosines of the normal with light and view and of the light with the half
    vector: T(cos_i) T(cos_o) / T(1)^2 and F(cos_lh) / F(1), T = 1 - F
    (:func:`fresnel_dielectric`); (1.0, 1.0) without a coat.

    >>> one = torch.tensor(1.0)
    >>> [round(float(f), 4) for f in coating_factors(one, one, one, 1.5)]
    [1.0, 1.0]
    """
    if coating <= 0:
        return 1.0, 1.0
    normal = fresnel_dielectric(torch.ones((), dtype=cos_i.dtype, device=cos_i.device), coating)
    diffuse = (1 - fresnel_dielectric(cos_i, coating)) * (1 - fresnel_dielectric(cos_o, coating)) / (1 - normal) ** 2
    return diffuse, fresnel_dielectric(cos_lh, coating) / normal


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
    if brdf.specular > 0 or brdf.coating > 0:
        cos_o = (normal * omega_v).sum(-1)
        half = F.normalize(omega_l + omega_v, dim=-1)
        through, reflected = coating_factors(cos_i, cos_o, (omega_l * half).sum(-1), brdf.coating)
        value = value * (through[..., None] if torch.is_tensor(through) else through)
        if brdf.specular > 0:
            lobe = ggx_lobe(cos_i, cos_o, (normal * half).sum(-1), brdf.roughness)
            value = value + brdf.specular * (lobe * reflected)[..., None]
    return value if shadowed is None else value * (~shadowed)[..., None]
