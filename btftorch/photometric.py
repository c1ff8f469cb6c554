"""Per-pixel photometric stereo (Woodham 1980): normals and albedo from images under known
lights, each pixel on its own, and the baseline height a user would pick from them (least
squares, then Frankot-Chellappa integration); and the lights' distance an object capture's
samples say (:func:`choose_light_distance`: a dome's lights are near), and the exponent its
display-encoded files' tone curve asks for (:func:`choose_response`).
"""

from __future__ import annotations

import math

import torch

from .errors import BtfInputError
from .geometry import config_directions, light_vectors
from .integration import MIN_NZ, integrate_normals

#: Lights whose (K, 3) matrix has a smaller ratio of least to largest singular value are
#: taken as coplanar: they do not determine a normal.
COPLANAR_RATIO = 0.02


def light_matrix(configs: torch.Tensor) -> torch.Tensor:
    """Unit light directions (K, 3) of configurations (K, 4) in radians."""
    return config_directions(configs.to(torch.float64))[0].to(torch.float32)


def check_lights(lights: torch.Tensor, *, regularised: bool) -> list[str]:
    """Refuse fewer than 3 lights; coplanar lights are an error unless a regulariser helps.

    Returns warnings (strings). The conditioning figure is the ratio of the smallest to the
    largest singular value of the (K, 3) light matrix (0: coplanar, 1: ideal).
    """
    k = lights.shape[0]
    if k < 3:
        raise BtfInputError(f"height from shading needs at least 3 lights, got {k}")
    sv = torch.linalg.svdvals(lights.double())
    ratio = (sv[-1] / sv[0]).item()
    if ratio < COPLANAR_RATIO:
        msg = (
            f"the {k} lights are nearly coplanar (singular-value ratio {ratio:.3g} < {COPLANAR_RATIO}): "
            "their directions do not determine the normals"
        )
        if not regularised:
            raise BtfInputError(msg)
        return [msg + "; the smoothness term decides what the images cannot"]
    return []


def normal_matrices(lights: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """Each pixel's normal matrix (P, 3, 3), sum over k of keep[k, p] l_k l_k^T, from lights
    (K, 3, P) and weights keep (K, P). Entry by entry: torch.einsum("kp,kip,kjp->pij") makes
    P tiny batched matrix products of it, 30x slower (2.4 s for 48 lights at 155 x 155).

    >>> lights = torch.tensor([[[1.0], [0.0], [1.0]], [[0.0], [2.0], [1.0]]])  # K = 2, P = 1
    >>> normal_matrices(lights, torch.tensor([[1.0], [0.5]]))[0].tolist()
    [[1.0, 0.0, 1.0], [0.0, 2.0, 1.0], [1.0, 1.0, 1.5]]
    """
    weighted = lights * keep[:, None]
    rows = [torch.stack([(weighted[:, i] * lights[:, j]).sum(0) for j in range(3)], -1) for i in range(3)]
    return torch.stack(rows, -2)


def quadratic_forms(lights: torch.Tensor, matrices: torch.Tensor) -> torch.Tensor:
    """l_k^T M_p l_k (K, P) of lights (K, 3, P) and symmetric matrices (P, 3, 3), entry by entry
    (2.3x faster than torch.einsum("kip,pij,kjp->kp"), for the reason of :func:`normal_matrices`).

    >>> quadratic_forms(torch.tensor([[[1.0], [2.0], [0.0]]]), torch.eye(3)[None] * 2).tolist()
    [[10.0]]
    """
    m = matrices.permute(1, 2, 0)  # (3, 3, P)
    diagonal = sum(lights[:, i] * lights[:, i] * m[i, i] for i in range(3))
    off = (
        lights[:, 0] * lights[:, 1] * m[0, 1]
        + lights[:, 0] * lights[:, 2] * m[0, 2]
        + lights[:, 1] * lights[:, 2] * m[1, 2]
    )
    return diagonal + 2 * off


def kept_samples(values: torch.Tensor, dark: float, bright: float, *, fewest: int) -> torch.Tensor:
    """(K, P) float64, 1 for the samples each pixel keeps of values (K, P): all but its `dark`
    share of darkest and `bright` share of brightest, keeping at least `fewest`.

    >>> kept_samples(torch.tensor([[3.0], [1.0], [2.0], [5.0], [4.0]]), 0.2, 0.2, fewest=3)[:, 0].tolist()
    [1.0, 0.0, 1.0, 0.0, 1.0]
    """
    k = values.shape[0]
    n_dark = max(0, min(int(dark * k), k - fewest))
    n_bright = max(0, min(int(bright * k), k - fewest - n_dark))
    if not (n_dark or n_bright):
        return torch.ones_like(values, dtype=torch.float64)
    rank = values.argsort(0).argsort(0)
    return ((rank >= n_dark) & (rank < k - n_bright)).to(torch.float64)


def raised(values: torch.Tensor, exponent: float) -> torch.Tensor:
    """values clamped at 0 and raised to `exponent` (:func:`choose_response`), or as they are at 1.

    >>> raised(torch.tensor([-1.0, 4.0]), 0.5).tolist(), raised(torch.tensor([-1.0]), 1.0).tolist()
    ([0.0, 2.0], [-1.0])
    """
    return values if exponent == 1 else values.clamp_min(0) ** exponent


def photometric_stereo(
    images: torch.Tensor,
    lights: torch.Tensor,
    intensity: torch.Tensor | None = None,
    *,
    drop_dark: float = 0.0,
    drop_bright: float = 0.0,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares normals (3, H, W) and albedo (C, H, W) (Woodham).

    images (K, C, H, W); lights (K, 3) unit, or (K, 3, H, W) per pixel (:func:`light_vectors`
    of near lights: direction times falloff); intensity (K, C) or None. The normal comes from
    the channel mean, the albedo per channel. With the defaults every sample counts (the
    baseline, no outlier handling); drop_dark / drop_bright leave out that share of each
    pixel's darkest / brightest samples (shadows, highlights), keeping at least 3. weights
    (K, H, W) > 0: each sample's weight in the fit (e.g. height from shading's classes).

    >>> rows = [[0.0, 0, 1], [0.5, 0, 1], [0, 0.5, 1], [-0.4, -0.3, 1]]
    >>> lights = torch.nn.functional.normalize(torch.tensor(rows), dim=1)
    >>> n = torch.nn.functional.normalize(torch.tensor([0.2, -0.1, 1.0]), dim=0)
    >>> images = 0.5 * (lights @ n).clamp_min(0).reshape(4, 1, 1, 1)
    >>> normals, albedo = photometric_stereo(images, lights)
    >>> torch.allclose(normals[:, 0, 0], n, atol=1e-5), round(albedo.item(), 5)
    (True, 0.5)
    """
    k, c, h, w = images.shape
    per_pixel = lights.ndim == 4
    check_lights(lights[:, :, h // 2, w // 2] if per_pixel else lights, regularised=False)
    e = images.new_ones(k, c) if intensity is None else intensity
    gray = (images / e[:, :, None, None]).mean(1).reshape(k, -1)  # (K, HW)
    keep = kept_samples(gray, drop_dark, drop_bright, fewest=3)  # (K, HW)
    if weights is not None:
        keep = keep * weights.reshape(k, -1).double()
    lk = (lights if per_pixel else lights[:, :, None, None]).double().expand(k, 3, h, w).reshape(k, 3, -1)
    # Per-pixel normal equations: each pixel may keep a different subset of lights.
    ata = normal_matrices(lk, keep)
    atb = torch.einsum("kp,kip,kp->pi", keep, lk, gray.double())
    g = torch.linalg.solve(ata, atb).T.float()  # (3, HW)
    n = g / g.norm(dim=0, keepdim=True).clamp_min(1e-8)
    n = torch.where(n[2:3] > MIN_NZ, n, n.new_tensor([[0.0], [0.0], [1.0]]))
    n = n / n.norm(dim=0, keepdim=True)
    shading = (lk.float() * n[None]).sum(1).clamp_min(0) * keep.float()
    flat = images.reshape(k, c, -1)
    albedo = (flat * e[:, :, None] * shading[:, None]).sum(0) / ((e[:, :, None] * shading[:, None]) ** 2).sum(
        0
    ).clamp_min(1e-8)
    return n.reshape(3, h, w), albedo.reshape(c, h, w)


def baseline(
    images: torch.Tensor, configs: torch.Tensor, intensity: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The baseline a user would pick: LS photometric stereo + Frankot-Chellappa. (height, albedo)."""
    n, albedo = photometric_stereo(images, light_matrix(configs), intensity)
    return integrate_normals(n), albedo


#: The light distances :func:`choose_light_distance` tries, in image sides (the larger of H, W):
#: from distant to twice the side (RTI domes measured at about 6).
LIGHT_DISTANCES = (math.inf, 32.0, 22.6, 16.0, 11.3, 8.0, 5.7, 4.0, 2.8, 2.0)
#: A finite distance is taken only if it lowers the leave-one-out error by this share: distant
#: lights are what a calibration file says, and a few lights' error is noisy.
LIGHT_DISTANCE_GAIN = 0.02
#: At most this many texels judge the distance (a regular subsample).
LIGHT_DISTANCE_TEXELS = 1 << 15
#: Fewer lights leave too few degrees of freedom over the 3 of a normal to judge a distance by.
LIGHT_DISTANCE_MIN_LIGHTS = 6


def leave_one_out_error(
    images: torch.Tensor,
    lights: torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
    response: float = 1.0,
    trim: float = 0.0,
) -> float:
    """The mean squared error of predicting each image (K, C, H, W) (channel mean) from the
    others by per-pixel least squares under lights (K, 3, H, W) (:func:`light_vectors`), after
    one least-squares gain per image (an exposure or a lamp's power is not the geometry); mask
    (H, W) bool: the pixels counted. response: the model is fitted to the values raised to it,
    and its predictions raised to 1 / response are compared with the values
    (:func:`choose_response`). trim: each pixel's share of darkest and of brightest samples left
    out of the fit and of the error, as :func:`photometric_stereo`'s drop_dark / drop_bright
    (at least 4 kept); 0: every sample counts. Closed form: the residual of the fit to the kept
    samples, divided by 1 - its leverage."""
    k = images.shape[0]
    gray = images.mean(1).reshape(k, -1).double()
    a = lights.double().reshape(k, 3, -1)  # (K, 3, P)
    if mask is not None:
        a, gray = a[:, :, mask.reshape(-1)], gray[:, mask.reshape(-1)]
    # A power keeps the order of the values: the kept samples are the same for every response.
    keep = kept_samples(gray, trim, trim, fewest=4)  # (K, P)
    modelled = gray.clamp_min(0) ** response
    inverse = torch.linalg.inv(normal_matrices(a, keep))  # (P, 3, 3)
    fit = torch.einsum("pij,pj->ip", inverse, torch.einsum("kjp,kp->pj", a, keep * modelled))  # (3, P)
    residual = modelled - torch.einsum("kip,ip->kp", a, fit)
    leverage = keep * quadratic_forms(a, inverse)
    predicted = (modelled - residual / (1 - leverage).clamp_min(1e-3)).clamp_min(0) ** (1 / response)
    kept = keep * predicted
    gain = (kept * gray).sum(1, keepdim=True) / (kept * predicted).sum(1, keepdim=True).clamp_min(1e-20)
    return float((keep * (gain * predicted - gray).square()).sum() / keep.sum())


def choose_light_distance(
    images: torch.Tensor, lights: torch.Tensor, *, mask: torch.Tensor | None = None, response: float = 1.0
) -> tuple[float, dict[float, float]]:
    """The distance (texels from the image centre) of an object capture's lights that its
    images (K, C, H, W) under unit lights (K, 3) say best: the one of LIGHT_DISTANCES (times the
    larger image side) of least :func:`leave_one_out_error`, where it beats distant lights by
    LIGHT_DISTANCE_GAIN and is not the nearest tried; inf (distant) otherwise or with fewer than
    LIGHT_DISTANCE_MIN_LIGHTS; response: the exponent the model takes the values to
    (:func:`leave_one_out_error`). Returns it and each tried distance's error."""
    k = images.shape[0]
    if k < LIGHT_DISTANCE_MIN_LIGHTS:
        return math.inf, {}
    return _distances(images, lights, mask, (response,))[response]


def _judged(images: torch.Tensor, mask: torch.Tensor | None) -> tuple[int, torch.Tensor, torch.Tensor | None]:
    """The stride, images and mask the lights' model is judged on: the light field is smooth, so
    every stride-th texel judges it as well as all (and in a tenth of the time on a 487 x 439
    capture)."""
    h, w = images.shape[-2:]
    stride = max(1, math.ceil(math.sqrt(h * w / LIGHT_DISTANCE_TEXELS)))
    return stride, images[..., ::stride, ::stride], None if mask is None else mask[::stride, ::stride]


def _distances(
    images: torch.Tensor, lights: torch.Tensor, mask: torch.Tensor | None, responses: tuple[float, ...]
) -> dict[float, tuple[float, dict[float, float]]]:
    """:func:`choose_light_distance` for each of `responses`, each distance's light field made once."""
    h, w = images.shape[-2:]
    stride, judged, kept = _judged(images, mask)
    errors: dict[float, dict[float, float]] = {response: {} for response in responses}
    for factor in LIGHT_DISTANCES:
        field = light_vectors(lights, (h, w), factor * max(h, w), stride=stride)
        for response in responses:
            errors[response][factor * max(h, w)] = leave_one_out_error(judged, field, mask=kept, response=response)
    chosen = {}
    for response, tried in errors.items():
        best = min(tried, key=tried.get)
        # An error still falling at the nearest distance tried locates no light: the lights' change
        # across the field explains something else there (DiLiGenT pot2, whose calibrated distant
        # lights lost 1.2 deg of normal error at twice the side).
        located = best != LIGHT_DISTANCES[-1] * max(h, w)
        clearly = tried[best] < (1 - LIGHT_DISTANCE_GAIN) * tried[math.inf]
        chosen[response] = (best if located and clearly else math.inf), tried
    return chosen


#: The exponents :func:`choose_response` tries. A display-encoded file (JPEG, an 8-bit PNG) is
#: decoded by the sRGB curve, but the camera's tone curve is its own: the RTI domes' samples
#: under their lights are most consistent (leave-one-out) at 0.4-0.65 (BENCHMARKS.md).
RESPONSES = (1.0, 0.8, 0.65, 0.5, 0.4)
#: An exponent other than 1 is taken only if it lowers the leave-one-out error by this share.
RESPONSE_GAIN = 0.02


def choose_response(
    images: torch.Tensor,
    lights: torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
    distance: float | None = None,
    trim: float = 0.0,
) -> tuple[float, float, dict[float, float]]:
    """The exponent p (one of RESPONSES) to which the decoded values of a display-encoded object
    capture are raised before modelling them: the one under which per-pixel Lambertian least
    squares predicts each sample from the others best, measured on the values themselves
    (:func:`leave_one_out_error`, its predictions raised to 1 / p), where it beats 1 by
    RESPONSE_GAIN. A radiometric self-calibration: a camera's tone curve is rarely the sRGB
    curve its JPEGs are decoded by, and a power of the values absorbs the difference.
    trim: each pixel's share of darkest and brightest samples out of the judgement, as the
    solver that takes p leaves them out: a power below 1 sharpens the Lambertian lobe, and
    judged on the highlights it would mimic a gloss instead of undoing a tone curve (a capture
    of a glossy object encoded by the exact sRGB curve chose 0.5 untrimmed; BENCHMARKS.md).
    distance: the lights' (texels); None: chosen for each exponent (:func:`choose_light_distance`,
    every sample counting). Returns (p, the lights' distance under it, each exponent's error);
    (1, the distance, {}) with fewer than LIGHT_DISTANCE_MIN_LIGHTS images.

    >>> up = torch.tensor([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.6, 0.8], [-0.6, 0.0, 0.8],
    ...                    [0.0, -0.6, 0.8], [0.5, 0.5, 0.707]])
    >>> normals = torch.nn.functional.normalize(torch.rand(3, 8, 8) * torch.tensor([0.6, 0.6, 1.0])[:, None, None]
    ...                                         + torch.tensor([-0.3, -0.3, 1.0])[:, None, None], dim=0)
    >>> lambert = torch.einsum("ki,ihw->khw", torch.nn.functional.normalize(up, dim=1), normals)[:, None]
    >>> choose_response(lambert.clamp_min(0) ** 2, up, distance=math.inf, trim=0.2)[0]  # a tone curve of 1/2
    0.5
    """
    k, _, h, w = images.shape
    if k < LIGHT_DISTANCE_MIN_LIGHTS:
        return 1.0, math.inf if distance is None else distance, {}
    stride, judged, kept = _judged(images, mask)
    if distance is None:
        distances = {response: chosen for response, (chosen, _) in _distances(images, lights, mask, RESPONSES).items()}
    else:
        distances = dict.fromkeys(RESPONSES, distance)
    errors = {}
    for response in RESPONSES:
        field = light_vectors(lights, (h, w), distances[response], stride=stride)
        errors[response] = leave_one_out_error(judged, field, mask=kept, response=response, trim=trim)
    best = min(errors, key=errors.get)
    chosen = best if errors[best] < (1 - RESPONSE_GAIN) * errors[1.0] else 1.0
    return chosen, distances[chosen], errors


def near_light_ratio(normals: torch.Tensor, lights: torch.Tensor, distance: float) -> torch.Tensor | None:
    """(K, 1, H, W): the Lambertian shading of normals (3, H, W) under lights (K, 3) unit at
    `distance` texels (:func:`light_vectors`) over their shading as distant lights, to scale a
    render of distant lights into one of near lights (its cast shadows stay the distant
    lights'); 1 where the distant light grazes the normal (the render is dark there anyway),
    at most 4. None for distant lights: nothing to scale."""
    if math.isinf(distance):
        return None
    near = (light_vectors(lights, tuple(normals.shape[-2:]), distance) * normals[None]).sum(1).clamp_min(0)
    far = torch.einsum("ki,ihw->khw", lights, normals)
    ratio = torch.where(far > 0.05, near / far.clamp_min(0.05), torch.ones_like(far)).clamp(0, 4)
    return ratio[:, None]
