"""Take a recovered material elsewhere: the maps material tools read, its lobe, and a Mitsuba 3 scene.

``export_material`` writes, into an empty folder (``name`` = "material" here):

* ``material_height.exr``: the height in texels (one channel, Y), as btftorch reads it back.
* ``material_displacement.exr`` and ``.png`` (16-bit, linear): the height as a map in [0, 1];
  height = displacement_offset + displacement_scale * value (texels), or, as Blender's
  Displacement node has it, (value - displacement_midlevel) * displacement_scale. One texel is
  1/W of the unit plane, so the scale in scene units (plane width 1) is displacement_scale / W.
* ``material_normal.png`` (8-bit, no sRGB curve, 0.5 + 0.5 n) and ``material_normal.exr``
  (unit normals, float): tangent-space normals in the OpenGL convention (+Y, "green up"):
  R = +x = image right (+u), G = +y = image up (toward row 0), B = +z out of the surface.
  CONVENTIONS' surface frame is already y up (y = -row), so its normals are written as they
  are; a DirectX (-Y) tool flips G. The per-pixel normals where the recovery made them,
  else the height's own (:meth:`HfsResult.surface_normals`).
* ``material_albedo.exr`` (linear) and ``material_albedo.png`` (8-bit sRGB), clamped to [0, 1]:
  a reflectance outside it (a recovery's noise) makes renderers return negative or runaway
  light. The recovery's own albedo stays in the run's hfs/albedo.exr.
* ``material.json``: the fitted lobe (GGX alpha, perceptual roughness sqrt(alpha), specular),
  the units, the files, btftorch's version.
* ``scene.xml``: Mitsuba 3 renders the material on a unit plane and a sphere side by side.

The scene's BSDF is Mitsuba's ``roughplastic`` (GGX, int_ior 1.49) in a ``normalmap``: the
diffuse reflectance is the albedo map, alpha the fitted roughness, and specular_reflectance
specular / F0 (F0 the plastic's Fresnel reflectance at normal incidence), so at normal
incidence its lobe is :class:`btftorch.brdf.Brdf`'s. Under a fitted clear coat (Brdf.coating,
the same index 1.49) the lobes agree at every angle; without one, towards grazing angles
Mitsuba's lobe is brighter, its diffuse term within a few per cent of Lambert.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, fields
from pathlib import Path

import torch

from . import __version__
from .errors import BtfInputError, run_command
from .hfs import load_outputs
from .hfs_solver import HfsResult
from .io import atomic_write, encode_normals, write_exr, write_height, write_image

#: Mitsuba's roughplastic interior and exterior indices of refraction (its defaults).
INT_IOR = 1.49
EXT_IOR = 1.000277


def _plastic(brdf) -> tuple[float, float]:
    """The roughplastic's interior index (the fitted coat's, else INT_IOR) and the
    specular_reflectance that makes its lobe btftorch's at normal incidence: specular / F0,
    F0 the plastic's Fresnel reflectance there."""
    ior = brdf.coating if brdf.coating > 0 else INT_IOR
    return ior, brdf.specular / ((ior / EXT_IOR - 1) / (ior / EXT_IOR + 1)) ** 2


#: The smallest GGX alpha the scene gets: alpha 0 is a delta, and btftorch.brdf takes any
#: roughness below this as this too.
MIN_ALPHA = 1e-3
#: Texture repeats (u, v) on the sphere of radius 0.5: texels about the plane's size at the
#: equator (circumference pi) and along a meridian (length pi / 2); a map that does not tile
#: shows its seams there.
SPHERE_UV_REPEAT = (3.0, 1.5)
#: The plane's and the sphere's centres along x (scene units; the plane is 1 wide).
PLANE_X, SPHERE_X = -0.6, 0.6
#: A file-name token: no separators, nothing a shell or an XML attribute would mangle.
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


@dataclass(frozen=True)
class MaterialExport:
    """The files one export wrote (absolute or as given, all in one folder)."""

    height_exr: Path
    displacement_exr: Path
    displacement_png: Path
    normal_png: Path
    normal_exr: Path
    albedo_exr: Path
    albedo_png: Path
    material_json: Path
    scene_xml: Path

    def files(self) -> tuple[Path, ...]:
        """Every file written, in the order of the fields."""
        return tuple(getattr(self, f.name) for f in fields(self))


@dataclass(frozen=True)
class Displacement:
    """A height map as a map in [0, 1]: height = offset + scale * value (texels)."""

    value: torch.Tensor
    scale: float
    offset: float

    @property
    def midlevel(self) -> float:
        """The value at height 0 (the reference plane), as Blender's Displacement node takes it."""
        return -self.offset / self.scale if self.scale > 0 else 0.0


def displacement(height: torch.Tensor) -> Displacement:
    """Height (H, W) texels as a [0, 1] map; a flat height is all 0 with scale 0, so that
    offset + scale * value stays the height.

    >>> d = displacement(torch.tensor([[-1.0, 0.0, 3.0]]))
    >>> d.value.tolist(), d.scale, d.offset, d.midlevel
    ([[0.0, 0.25, 1.0]], 4.0, -1.0, 0.25)
    """
    low, high = float(height.min()), float(height.max())
    scale = high - low
    value = (height - low) / scale if scale > 0 else torch.zeros_like(height)
    return Displacement(value=value.float(), scale=scale, offset=low)


def _check(recovered: HfsResult, name: str) -> None:
    """Refuse what would write unreadable maps, naming what is wrong."""
    if not _NAME.fullmatch(name):
        raise BtfInputError(f"material name {name!r}: use letters, digits, '_', '.' and '-' only")
    height, albedo = recovered.height, recovered.albedo
    if height.ndim != 2 or min(height.shape) < 2:
        raise BtfInputError(f"height must be (H, W) with H, W >= 2, got shape {tuple(height.shape)}")
    if albedo.ndim != 3 or albedo.shape[0] not in (1, 3) or albedo.shape[1:] != height.shape:
        raise BtfInputError(f"albedo must be (1 or 3, {height.shape[0]}, {height.shape[1]}), got {tuple(albedo.shape)}")
    if recovered.normals is not None and recovered.normals.shape != (3, *height.shape):
        raise BtfInputError(
            f"normals must be (3, {height.shape[0]}, {height.shape[1]}), got {tuple(recovered.normals.shape)}"
        )


def _empty_folder(out: Path) -> None:
    """Create `out`, or accept it empty: an export never mixes with or overwrites other files."""
    if out.exists() and not out.is_dir():
        raise BtfInputError(f"output folder '{out}' is a file")
    if out.is_dir() and any(out.iterdir()):
        raise BtfInputError(f"output folder '{out}' is not empty")
    out.mkdir(parents=True, exist_ok=True)


def _write_text(path: Path, text: str) -> None:
    with atomic_write(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")


def _material_json(recovered: HfsResult, files: MaterialExport, disp: Displacement, clamped: float, name: str) -> dict:
    """What a material tool needs besides the maps: the lobe, the scales and their units."""
    rows, cols = recovered.height.shape
    brdf = recovered.brdf
    return {
        "format": "btftorch.material/1",
        "name": name,
        "btftorch_version": __version__,
        "method": recovered.method,
        "size": {"width": cols, "height": rows},
        "periodic": recovered.periodic,
        "brdf": {
            "model": "Lambert + isotropic GGX (Smith shadowing), btftorch.brdf.Brdf, "
            + (f"under a clear coat of index {brdf.coating:g} (Fresnel)" if brdf.coating > 0 else "no Fresnel"),
            "coating_ior": brdf.coating,
            "specular": brdf.specular,
            "roughness_alpha": brdf.roughness,
            "roughness_perceptual": math.sqrt(brdf.roughness),
            "roughness_convention": "GGX alpha = perceptual roughness squared",
            "specular_units": "the lobe's weight on the albedo's scale (a white Lambertian texel is 1)",
        },
        "units": {
            "length": "texels (one texel width)",
            "texel_size_scene": 1.0 / cols,
            "scene": "the unit plane: the map spans width 1 and height H/W",
        },
        "displacement": {
            "exr": files.displacement_exr.name,
            "png": files.displacement_png.name,
            "height_exr": files.height_exr.name,
            "displacement_scale": disp.scale,
            "displacement_offset": disp.offset,
            "displacement_midlevel": disp.midlevel,
            "displacement_scale_scene": disp.scale / cols,
            "formula": "height [texels] = displacement_offset + displacement_scale * value "
            "= (value - displacement_midlevel) * displacement_scale",
        },
        "normal_map": {
            "png": files.normal_png.name,
            "exr": files.normal_exr.name,
            "convention": "OpenGL (+Y, green up): R = +x image right, G = +y image up, B = +z out",
            "png_encoding": "0.5 + 0.5 n, 8-bit, linear (no sRGB curve)",
            "exr_encoding": "unit normals, float32, R, G, B = x, y, z",
            "source": "per-pixel" if recovered.normals is not None else "height",
        },
        "albedo": {
            "exr": files.albedo_exr.name,
            "png": files.albedo_png.name,
            "png_encoding": "sRGB, 8-bit",
            "clamped_fraction": clamped,
        },
        "mitsuba": {
            "scene": files.scene_xml.name,
            "bsdf": "normalmap(roughplastic, distribution ggx)",
            "alpha": max(brdf.roughness, MIN_ALPHA),
            "int_ior": _plastic(brdf)[0],
            "specular_reflectance": _plastic(brdf)[1],
        },
    }


def _child(parent: ET.Element, tag: str, **attrs) -> ET.Element:
    return ET.SubElement(parent, tag, {k: str(v) for k, v in attrs.items()})


def _number(x: float) -> str:
    return f"{x:.9g}"


def _bitmap(parent: ET.Element, slot: str, filename: str, uv: tuple[float, float, bool]) -> None:
    """A raw bitmap texture (no colour conversion); uv = (repeat u, repeat v, flip v)."""
    tex = _child(parent, "texture", type="bitmap", name=slot)
    _child(tex, "string", name="filename", value=filename)
    _child(tex, "boolean", name="raw", value="true")
    su, sv, flip = uv
    to_uv = _child(tex, "transform", name="to_uv")
    _child(to_uv, "scale", x=_number(su), y=_number(-sv if flip else sv))
    if flip:
        _child(to_uv, "translate", x="0", y=_number(sv))


def _material(parent: ET.Element, recovered: HfsResult, files: MaterialExport, uv: tuple[float, float, bool]) -> None:
    """The normal-mapped roughplastic, its textures mapped by `uv`."""
    outer = _child(parent, "bsdf", type="normalmap")
    _bitmap(outer, "normalmap", files.normal_png.name, uv)
    inner = _child(outer, "bsdf", type="roughplastic")
    _child(inner, "string", name="distribution", value="ggx")
    _child(inner, "float", name="alpha", value=_number(max(recovered.brdf.roughness, MIN_ALPHA)))
    int_ior, specular_reflectance = _plastic(recovered.brdf)
    _child(inner, "float", name="int_ior", value=_number(int_ior))
    _child(inner, "float", name="ext_ior", value=_number(EXT_IOR))
    _child(inner, "float", name="specular_reflectance", value=_number(specular_reflectance))
    _bitmap(inner, "diffuse_reflectance", files.albedo_exr.name, uv)


def _scene_xml(recovered: HfsResult, files: MaterialExport) -> str:
    """A Mitsuba 3 scene (y up, camera on +z): the map on a unit plane facing the camera and on a
    sphere of diameter 1 beside it, under a constant sky and a directional light from the upper
    left. Rectangle uv has v up, bitmaps row 0 at v = 0: the plane flips v so the map stands
    upright, not mirrored, and its shading frame has t = +y, the normal map's G. resx, resy and
    spp are defaults a caller overrides (mitsuba -D, mi.load_file(..., spp=4))."""
    rows, cols = recovered.height.shape
    scene = ET.Element("scene", version="3.0.0")
    for key, value in (("spp", 64), ("resx", 512), ("resy", 256)):
        _child(scene, "default", name=key, value=value)
    _child(_child(scene, "integrator", type="path"), "integer", name="max_depth", value=8)
    sensor = _child(scene, "sensor", type="perspective")
    _child(sensor, "float", name="fov", value=40)
    _child(_child(sensor, "transform", name="to_world"), "lookat", origin="0, 0, 4", target="0, 0, 0", up="0, 1, 0")
    _child(_child(sensor, "sampler", type="independent"), "integer", name="sample_count", value="$spp")
    film = _child(sensor, "film", type="hdrfilm")
    _child(film, "integer", name="width", value="$resx")
    _child(film, "integer", name="height", value="$resy")
    _child(_child(scene, "emitter", type="constant"), "rgb", name="radiance", value="0.25")
    sun = _child(scene, "emitter", type="directional")
    _child(sun, "vector", name="direction", value="1, -1, -1")
    _child(sun, "rgb", name="irradiance", value="3")
    plane = _child(scene, "shape", type="rectangle")
    to_world = _child(plane, "transform", name="to_world")
    _child(to_world, "scale", x="0.5", y=_number(0.5 * rows / cols), z="1")
    _child(to_world, "translate", x=_number(PLANE_X), y="0", z="0")
    _material(plane, recovered, files, (1.0, 1.0, True))
    sphere = _child(scene, "shape", type="sphere")
    to_world = _child(sphere, "transform", name="to_world")
    _child(to_world, "rotate", x="1", angle="-90")  # the pole (+z) up
    _child(to_world, "scale", value="0.5")
    _child(to_world, "translate", x=_number(SPHERE_X), y="0", z="0")
    _material(sphere, recovered, files, (*SPHERE_UV_REPEAT, False))
    ET.indent(scene)
    return ET.tostring(scene, encoding="unicode") + "\n"


def export_material(recovered: HfsResult, out: Path, *, name: str = "material") -> MaterialExport:
    """Write the recovered material's maps, material.json and scene.xml into `out` (created, or
    empty), each file atomically; see the module's docstring for what each holds."""
    _check(recovered, name)
    out = Path(out)
    _empty_folder(out)
    files = MaterialExport(
        height_exr=out / f"{name}_height.exr",
        displacement_exr=out / f"{name}_displacement.exr",
        displacement_png=out / f"{name}_displacement.png",
        normal_png=out / f"{name}_normal.png",
        normal_exr=out / f"{name}_normal.exr",
        albedo_exr=out / f"{name}_albedo.exr",
        albedo_png=out / f"{name}_albedo.png",
        material_json=out / "material.json",
        scene_xml=out / "scene.xml",
    )
    height = recovered.height.detach().float()
    disp = displacement(height)
    write_height(files.height_exr, height)
    write_exr(files.displacement_exr, disp.value[None])
    write_image(files.displacement_png, disp.value[None], bits=16, srgb=False)
    normals = recovered.surface_normals().detach().float()
    write_image(files.normal_png, encode_normals(normals), bits=8, srgb=False)
    write_exr(files.normal_exr, normals)
    raw = recovered.albedo.detach().float().expand(3, -1, -1)
    albedo = raw.clamp(0, 1)
    clamped = int((albedo != raw).sum()) / albedo.numel()
    write_exr(files.albedo_exr, albedo)
    write_image(files.albedo_png, albedo, bits=8, srgb=True)
    material = _material_json(recovered, files, disp, clamped, name)
    _write_text(files.material_json, json.dumps(material, indent=2) + "\n")
    _write_text(files.scene_xml, _scene_xml(recovered, files))
    return files


def _load_run(run_dir: Path) -> HfsResult:
    """The hfs stage's recovery in a run folder, or BtfInputError naming what is missing."""
    if not run_dir.is_dir():
        raise BtfInputError(f"run folder '{run_dir}' does not exist")
    if not (run_dir / "hfs").is_dir():
        raise BtfInputError(f"run folder '{run_dir}' has no hfs/ (run the hfs stage first)")
    recovered = load_outputs(run_dir)
    if recovered is None:
        raise BtfInputError(f"'{run_dir / 'hfs'}' has no height.exr")
    return recovered


def main(argv: list[str] | None = None) -> int:
    """``btftorch-export RUN_DIR OUT_DIR``: the material a run's hfs stage recovered, as maps, material.json and a
    Mitsuba 3 scene."""
    parser = argparse.ArgumentParser(prog="btftorch-export", description=main.__doc__.split(": ", 1)[1])
    parser.add_argument("run_dir", type=Path, help="a run folder with hfs/ (height.exr, albedo.exr)")
    parser.add_argument("out_dir", type=Path, help="the folder to write (created, or empty)")
    parser.add_argument("--name", default="material", help="the maps' file-name prefix (default: material)")
    args = parser.parse_args(argv)
    return run_command(
        "btftorch-export",
        lambda: export_material(_load_run(args.run_dir), args.out_dir, name=args.name),
        lambda files: f"{len(files.files())} files in {args.out_dir}; render with: mitsuba {files.scene_xml}",
    )


if __name__ == "__main__":
    sys.exit(main())
