"""An independent ground-truth renderer: Mitsuba 3 rendering a height map as btftorch renders it.

Optional: needs ``pip install btftorch[oracle]`` (mitsuba). Two variants: ``scalar_rgb`` (the
default: it needs nothing else, and a seed gives the same image on every machine) and
``llvm_ad_rgb`` (several times faster; needs libLLVM >= 19, e.g. Debian's ``libllvm19``; with an
older libLLVM it aborts the process, so :func:`llvm_available` probes it in a subprocess). The
two variants draw their samples differently: with interreflection or box pixels the same seed
gives different noise, so a truth is reproducible within one variant.

Conventions (CONVENTIONS.md, as in :func:`btftorch.render.render`):

* Surface frame x right (+column), y up (-row), z the normal; a height of 1.0 is one texel.
  Texel (r, c) is at (x, y) = (c, -r); the reference plane is z = 0 (heights are not re-centred).
* Configurations (N, 4) in radians (theta_l, phi_l, theta_v, phi_v); both directions point
  away from the surface.
* Rectified images: pixel (r, c) shows what the view ray through the point (c, -r, 0) of the
  reference plane hits first. Radiance: a directional light of irradiance pi, so a Lambertian
  texel of albedo rho facing the light at theta_i gives rho cos(theta_i).

Scene. The height is a triangle mesh with a vertex at every texel centre (two triangles per
cell, split along the (r, c)-(r + 1, c + 1) diagonal), per-vertex shading normals from
btftorch's central-difference slopes (:func:`btftorch.heightfield.height_slopes`), and
per-vertex albedo (a ``mesh_attribute`` texture, linear across each triangle; roughplastic:
uniform albedo only). Periodic
tiles are repeated K x K around the centre tile (K odd, enough for every shadow and view ray
of the configurations to stay inside); otherwise the edges extend outward (btftorch's
``boundary="clamp"``). The mesh is built at unit tile size (lengths divided by the tile's
width) because Mitsuba's ray epsilons are absolute.

Pixels: ``pixel="box"`` averages ``spp`` jittered samples over each pixel's footprint (one
texel; box filter); ``pixel="centre"`` shoots one ray through the texel centre (moved by
CENTRE_OFFSET so it does not hit a mesh vertex exactly), as btftorch does: with direct light
only (max_depth = 2) that image is deterministic.
"""

from __future__ import annotations

import functools
import math
import subprocess
import sys

import numpy as np
import torch

from .errors import BtfInputError
from .geometry import config_directions
from .heightfield import height_slopes
from .progress import Progress

#: The default variant (reproducible everywhere, needs no libLLVM) and the fast one.
VARIANT = "scalar_rgb"
LLVM_VARIANT = "llvm_ad_rgb"
VARIANTS = (VARIANT, LLVM_VARIANT)
#: Seconds the llvm probe may take (importing mitsuba and rendering 4 pixels).
LLVM_PROBE_SECONDS = 120
#: Irradiance of the directional light (W/m^2 in Mitsuba's units): pi gives L = albedo cos(theta).
IRRADIANCE = math.pi
#: Ray offset from the texel centre in pixel="centre" mode (texels, along +column and +row):
#: unequal, so the ray hits neither a vertex nor the cell diagonal.
CENTRE_OFFSET = (2e-3, 1e-3)
#: View rays start this far above the highest point of the scene (unit-tile lengths).
SENSOR_CLEARANCE = 1.0
#: Pixel sampling modes.
PIXEL_MODES = ("box", "centre")
#: BSDFs offered.
BSDFS = ("diffuse", "roughplastic")
#: Path depths (Mitsuba's max_depth): direct light only (the camera ray, then the light: cast
#: shadows, no interreflection), and unlimited bounces.
DIRECT_LIGHT = 2
ALL_BOUNCES = -1


def available() -> bool:
    """True when mitsuba imports and its scalar_rgb variant can be set (never raises)."""
    try:
        import mitsuba as mi

        mi.set_variant(VARIANT)
        return True
    except Exception:  # noqa: BLE001 - any failure means "not available"
        return False


@functools.cache
def llvm_available() -> bool:
    """True when Mitsuba's llvm variant renders here: probed once per process in a subprocess,
    because with libLLVM older than 19 it aborts the process instead of raising."""
    probe = (
        "import mitsuba as mi; mi.set_variant('llvm_ad_rgb'); "
        "s = mi.load_dict({'type': 'scene', 'integrator': {'type': 'path'}, 'sensor': {'type': 'orthographic', "
        "'film': {'type': 'hdrfilm', 'width': 2, 'height': 2}}}); mi.render(s, spp=1)"
    )
    try:
        done = subprocess.run(
            [sys.executable, "-c", probe], capture_output=True, timeout=LLVM_PROBE_SECONDS, check=False
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


def _mitsuba(variant: str = VARIANT):
    """The mitsuba module with `variant` set, or BtfInputError."""
    if variant not in VARIANTS:
        raise BtfInputError(f"variant must be one of {VARIANTS}, got {variant!r}")
    if variant == LLVM_VARIANT and not llvm_available():
        raise BtfInputError(
            f"variant={LLVM_VARIANT!r}: Mitsuba's llvm variant does not run here (it needs libLLVM >= 19, "
            "e.g. apt-get install libllvm19); use variant='scalar_rgb'"
        )
    try:
        import mitsuba as mi

        mi.set_variant(variant)
    except Exception as exc:  # noqa: BLE001
        raise BtfInputError(
            f"the Mitsuba oracle needs mitsuba with the {variant} variant "
            f"(pip install 'btftorch[oracle]'): {type(exc).__name__}: {exc}"
        ) from None
    return mi


def tile_repeats(height: torch.Tensor, configs: torch.Tensor) -> int:
    """K (odd) of the K x K tiling of a periodic tile: K = 2 ceil(relief tan(theta_max) / size) + 1,
    relief in texels, size = the tile's smaller side, theta_max the largest theta of the configs."""
    relief = float(height.max() - height.min())
    reach = relief * math.tan(float(configs[:, [0, 2]].max()))
    return 2 * math.ceil(reach / min(height.shape)) + 1


def _grid_index(n: int, margin: int, periodic: bool) -> torch.Tensor:
    """Texel indices of the mesh's vertex rows (or columns): -margin .. n + margin - 1, wrapped or clamped."""
    idx = torch.arange(-margin, n + margin)
    return idx % n if periodic else idx.clamp(0, n - 1)


def _margins(height: torch.Tensor, configs: torch.Tensor, periodic: bool) -> tuple[int, int]:
    """Texels of mesh around the tile, per axis (rows, columns): at least 1, so that the pixel
    footprints of the border texels (half a texel beyond the centres) lie on the mesh."""
    rows_h, cols_w = height.shape
    if periodic:
        k = tile_repeats(height, configs) // 2
        return k * rows_h + 1, k * cols_w + 1
    relief = float(height.max() - height.min())
    m = math.ceil(relief * math.tan(float(configs[:, [0, 2]].max()))) + 2
    return m, m


def _mesh_arrays(height: torch.Tensor, albedo: torch.Tensor, margins: tuple[int, int], periodic: bool, scale: float):
    """Vertex positions (V, 3), normals (V, 3), colours (V, 3) and faces (F, 3) of the height mesh,
    in unit-tile lengths (texels times `scale`). Vertex (a, b) is texel (a - m_r, b - m_c)."""
    rows_h, cols_w = height.shape
    ri = _grid_index(rows_h, margins[0], periodic)
    ci = _grid_index(cols_w, margins[1], periodic)
    h = height.double()[ri][:, ci]
    dx, dy = height_slopes(h, periodic=False)  # central differences inside: the tile's own slopes
    n = torch.stack((-dx, -dy, torch.ones_like(h)), -1)
    n = n / n.norm(dim=-1, keepdim=True)
    rows = torch.arange(len(ri), dtype=torch.float64) - margins[0]
    cols = torch.arange(len(ci), dtype=torch.float64) - margins[1]
    rr, cc = torch.meshgrid(rows, cols, indexing="ij")
    pos = torch.stack((cc, -rr, h), -1) * scale
    rgb = albedo.double()[:, ri][:, :, ci]
    rgb = rgb.expand(3, -1, -1) if rgb.shape[0] == 1 else rgb[:3]
    nr, nc = h.shape
    v = torch.arange(nr * nc).reshape(nr, nc)
    a, b, c, d = v[:-1, :-1], v[:-1, 1:], v[1:, :-1], v[1:, 1:]  # (r, c), (r, c+1), (r+1, c), (r+1, c+1)
    faces = torch.cat((torch.stack((a, c, d), -1).reshape(-1, 3), torch.stack((a, d, b), -1).reshape(-1, 3)))
    return pos.reshape(-1, 3), n.reshape(-1, 3), rgb.permute(1, 2, 0).reshape(-1, 3), faces  # CCW from +z


def _bsdf_dict(bsdf: str, roughness: float, albedo: torch.Tensor) -> dict:
    """The BSDF: diffuse with the per-vertex albedo, or roughplastic (GGX) with a uniform one
    (Mitsuba's roughplastic needs its texture's mean, which a mesh attribute does not have)."""
    if bsdf == "diffuse":
        return {"type": "diffuse", "reflectance": {"type": "mesh_attribute", "name": "vertex_color"}}
    flat = albedo.flatten(1)
    if not bool((flat == flat[:, :1]).all()):
        raise BtfInputError("bsdf='roughplastic' supports a uniform albedo only (one value per channel)")
    rgb = (flat[:, 0].expand(3) if flat.shape[0] == 1 else flat[:3, 0]).tolist()
    reflectance = {"type": "rgb", "value": rgb}
    return {"type": "roughplastic", "diffuse_reflectance": reflectance, "alpha": roughness, "distribution": "ggx"}


def _mesh(mi, height, albedo, margins, periodic, scale, bsdf_dict):
    """A Mitsuba mesh of the height map with its BSDF."""
    pos, nrm, rgb, faces = _mesh_arrays(height, albedo, margins, periodic, scale)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf_dict)
    mesh = mi.Mesh("heightfield", pos.shape[0], faces.shape[0], props=props, has_vertex_normals=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = pos.numpy().astype(np.float32).ravel()
    params["vertex_normals"] = nrm.numpy().astype(np.float32).ravel()
    params["faces"] = faces.numpy().astype(np.uint32).ravel()
    params.update()
    mesh.add_attribute("vertex_color", 3, rgb.numpy().astype(np.float32).ravel().tolist())
    return mesh


def sensor_to_world(shape: tuple[int, int], omega_v: np.ndarray, scale: float, z_top: float, offset=(0.0, 0.0)):
    """The 4 x 4 `to_world` of Mitsuba's orthographic sensor for a rectified view.

    Mitsuba's film point (fx, fy) in [0, 1]^2 is the local point (1 - 2 fx, (1 - 2 fy) H / W)
    of the sensor; its ray runs along the local +z. Columns: the tile's half extents in x
    (sign flipped) and y, and minus the view direction; translation: the tile's middle on the
    plane z = 0 (plus `offset` texels along +column, +row) moved up the view ray above z_top.
    So the centre of pixel (r, c) looks at (c, -r, 0) texels, times `scale`.
    """
    rows_h, cols_w = shape
    half = 0.5 * cols_w * scale
    middle = np.array([(0.5 * (cols_w - 1) + offset[0]) * scale, -(0.5 * (rows_h - 1) + offset[1]) * scale, 0.0])
    # theta_v < 90 deg (checked): the floor only keeps a grazing view's lift finite.
    lift = (z_top + SENSOR_CLEARANCE) / max(float(omega_v[2]), 1e-6)
    m = np.eye(4)
    m[:3, 0] = (-half, 0.0, 0.0)
    m[:3, 1] = (0.0, half, 0.0)
    m[:3, 2] = -omega_v
    m[:3, 3] = middle + lift * omega_v
    return m


def _check(height, albedo, configs, bsdf, pixel, max_depth, spp):
    if height.ndim != 2 or min(height.shape) < 2:
        raise BtfInputError(f"height must be (H, W) with H, W >= 2, got shape {tuple(height.shape)}")
    if albedo.ndim != 3 or albedo.shape[1:] != height.shape or albedo.shape[0] not in (1, 3):
        raise BtfInputError(f"albedo must be (1 or 3, {height.shape[0]}, {height.shape[1]}), got {tuple(albedo.shape)}")
    if configs.ndim != 2 or configs.shape[1] != 4:
        raise BtfInputError(f"configs must be (N, 4) radians, got {tuple(configs.shape)}")
    thetas = configs[:, [0, 2]]
    if (thetas < 0).any() or (thetas >= math.pi / 2).any():
        raise BtfInputError("configs: theta_l and theta_v must lie in [0, pi/2)")
    if bsdf not in BSDFS:
        raise BtfInputError(f"bsdf must be one of {BSDFS}, got {bsdf!r}")
    if pixel not in PIXEL_MODES:
        raise BtfInputError(f"pixel must be one of {PIXEL_MODES}, got {pixel!r}")
    if pixel == "centre" and max_depth != DIRECT_LIGHT:
        raise BtfInputError("pixel='centre' is one ray per pixel: only for direct light (max_depth=2)")
    if spp < 1:
        raise BtfInputError(f"spp must be >= 1, got {spp}")


def render_mitsuba(
    height: torch.Tensor,
    albedo: torch.Tensor,
    configs: torch.Tensor,
    *,
    spp: int = 64,
    max_depth: int = DIRECT_LIGHT,
    seed: int = 0,
    bsdf: str = "diffuse",
    roughness: float = 0.3,
    periodic: bool = True,
    pixel: str = "box",
    variant: str = VARIANT,
    progress: bool = False,
) -> torch.Tensor:
    """Rectified images (N, C, H, W) float32 of a height map rendered by Mitsuba 3 (path tracer).

    height (H, W) texels; albedo (C, H, W), C = 1 or 3; configs (N, 4) radians. max_depth: 2 =
    direct light with cast shadows, -1 = with interreflection. bsdf: "diffuse" or "roughplastic"
    (GGX, alpha = roughness, int_ior 1.49; the albedo, which must be uniform, as its diffuse
    reflectance). periodic: tile K x K
    (:func:`tile_repeats`), else clamp the edges. pixel: "box" (spp jittered samples over the
    texel footprint) or "centre" (one ray through the texel centre, max_depth = 2 only).
    variant: "scalar_rgb" or "llvm_ad_rgb" (module docstring). The scene is built once; each
    configuration moves its sensor and light (no rebuild of the mesh's acceleration structure).
    progress: a bar on a terminal and lines in the log (:class:`btftorch.progress.Progress`).
    """
    _check(height, albedo, configs, bsdf, pixel, max_depth, spp)
    mi = _mitsuba(variant)
    rows_h, cols_w = height.shape
    scale = 1.0 / max(rows_h, cols_w)  # unit tile size
    margins = _margins(height, configs, periodic)
    mesh = _mesh(mi, height, albedo, margins, periodic, scale, _bsdf_dict(bsdf, roughness, albedo))
    z_top = float(height.max()) * scale
    omega_l, omega_v = (w.numpy() for w in config_directions(configs.double()))
    offset = CENTRE_OFFSET if pixel == "centre" else (0.0, 0.0)
    if pixel == "centre":
        sampler = {"type": "stratified", "sample_count": 1, "jitter": False, "seed": seed}
        spp = 1
    else:
        sampler = {"type": "independent", "sample_count": spp, "seed": seed}

    def sensor(k: int) -> dict:
        to_world = sensor_to_world((rows_h, cols_w), omega_v[k], scale, z_top, offset)
        film = {"type": "hdrfilm", "width": cols_w, "height": rows_h, "rfilter": {"type": "box"}, "pixel_format": "rgb"}
        return {
            "type": "orthographic",
            "to_world": mi.ScalarTransform4f(to_world.tolist()),
            "film": film,
            "sampler": sampler,
        }

    def light(k: int) -> dict:
        return {"type": "directional", "direction": (-omega_l[k]).tolist(), "irradiance": IRRADIANCE}

    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": max_depth},
            "sensor": sensor(0),
            "light": light(0),
            "heightfield": mesh,
        }
    )
    params = mi.traverse(scene)
    images = []
    bar = Progress(configs.shape[0], desc="mitsuba", unit="image", enabled=progress)
    for k in range(configs.shape[0]):
        if k:
            # Mitsuba's own constructors make the transforms, so a moved sensor or light is
            # exactly the one a new scene would have.
            params["sensor.to_world"] = mi.traverse(mi.load_dict(sensor(k)))["to_world"]
            params["light.to_world"] = mi.traverse(mi.load_dict(light(k)))["to_world"]
            params.update()
        img = np.array(mi.render(scene, spp=spp, seed=seed), dtype=np.float32)  # (H, W, 3)
        images.append(torch.from_numpy(img).permute(2, 0, 1)[: albedo.shape[0]])
        bar.update()
    bar.close()
    return torch.stack(images)
