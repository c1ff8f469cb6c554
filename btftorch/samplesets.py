"""Sample sets on disk: folders of images with their light and view directions
(docs/CONVENTIONS.md), read from a manifest, an RTI ``.lp`` file, the DiLiGenT layout or
angle-named files, and written with a manifest.

A sample set is refused when a pixel is NaN, infinite or beyond :data:`PIXEL_MAX` in
magnitude (the float16 range: radiance relative to a white reference never comes near it, so
such a value is a corrupt or unscaled file, and it overflows the solver's squares), when two
files are one configuration, when a manifest lists a file twice, and when its mask marks no
pixel. A light up to :data:`HORIZON_TOLERANCE_DEG` below the horizon (a calibration rounding)
is clamped to :data:`HORIZON_THETA_DEG` with a warning; further below it is refused.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import torch

from .conventions import (
    ALBEDO_NAME,
    CONFIG_KEYS,
    HEIGHT_NAME,
    MANIFEST_FORMAT,
    MANIFEST_NAME,
    MASK_NAME,
    angles,
    canonical_name,
    check_config_degrees,
    parse_angle_name,
)
from .errors import BtfInputError
from .io import (
    EXR_EXTS,
    HALF_MAX,
    IMAGE_EXTS,
    atomic_write,
    image_size,
    read_any,
    read_image,
    write_any,
    write_image,
)

#: Files of a sample-set folder that are not samples.
RESERVED_NAMES = (MASK_NAME, MANIFEST_NAME, HEIGHT_NAME, ALBEDO_NAME)
SPACES = ("rectified", "camera")
COLOR_SPACES = ("linear", "srgb")
#: Files of these types hold display-encoded 8- or 16-bit values (decoded by the sRGB curve
#: unless a manifest says linear): meta["display_encoded"] of :func:`read_sampleset`.
DISPLAY_ENCODED_EXTS = (".jpg", ".jpeg", ".png")
#: The largest pixel magnitude a sample set may hold (see the module docstring).
PIXEL_MAX = HALF_MAX
#: A light at most this far below the horizon (degrees) is taken as a calibration rounding.
HORIZON_TOLERANCE_DEG = 0.5
#: ... and clamped to this elevation from the normal: above the horizon, as the renderer and
#: the solver need (theta < 90), within the tolerance of where it was measured.
HORIZON_THETA_DEG = 89.9

log = logging.getLogger(__name__)


@dataclass
class SampleSet:
    """Sparse captured images (or a dense BTF) with their configurations.

    images: (N, C, H, W) float32, linear radiance.
    configs: (N, 4) float64, radians: theta_l, phi_l, theta_v, phi_v.
    light_intensity: (N, 3) float32 RGB scale of the light per image, or None (unit white).
    mask: (H, W) bool, True = valid pixel, or None (all valid).
    space: "rectified" or "camera".
    files: the image paths relative to the folder, as read (empty when not read from disk).
    meta: free metadata (image size, units, provenance).
    """

    images: torch.Tensor
    configs: torch.Tensor
    light_intensity: torch.Tensor | None = None
    mask: torch.Tensor | None = None
    space: str = "rectified"
    files: list[str] = field(default_factory=list)
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.images)
        if self.images.ndim != 4 or self.configs.shape != (n, 4):
            raise ValueError(
                f"SampleSet: images {tuple(self.images.shape)} and configs {tuple(self.configs.shape)} disagree"
            )
        if self.light_intensity is not None and self.light_intensity.shape != (n, 3):
            raise ValueError(f"SampleSet: light_intensity must be ({n}, 3), got {tuple(self.light_intensity.shape)}")
        if self.mask is not None and self.mask.shape != self.images.shape[-2:]:
            raise ValueError(
                f"SampleSet: mask {tuple(self.mask.shape)} does not match images {tuple(self.images.shape[-2:])}"
            )
        if self.space not in SPACES:
            raise ValueError(f"SampleSet: space must be one of {SPACES}, got {self.space!r}")

    def __len__(self) -> int:
        return self.images.shape[0]

    def configs_degrees(self) -> torch.Tensor:
        """Configurations (N, 4) float64 in degrees."""
        return torch.rad2deg(self.configs)

    def subset(self, index: torch.Tensor) -> "SampleSet":
        """The samples at `index` (a LongTensor of positions), with the same mask and space."""
        pick = index.tolist()
        return SampleSet(
            images=self.images[index],
            configs=self.configs[index],
            light_intensity=None if self.light_intensity is None else self.light_intensity[index],
            mask=self.mask,
            space=self.space,
            files=[self.files[i] for i in pick] if self.files else [],
            meta=dict(self.meta),
        )


@dataclass
class Entry:
    """One sample before its image is read: path relative to the folder, degrees, light
    intensity to record (manifest), or to divide the image by (DiLiGenT)."""

    file: str
    degrees: tuple[float, float, float, float]
    light: tuple[float, float, float] | None = None
    divide_by: tuple[float, float, float] | None = None


def _image_files(folder: Path, exclude: set[str]) -> list[str]:
    """Image files under ``folder`` (recursive) as sorted relative posix paths, without the
    reserved names and ``exclude`` (relative paths)."""
    rels = (p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
    skip = exclude | set(RESERVED_NAMES)
    return sorted(r for r in rels if Path(r).suffix.lower() in IMAGE_EXTS and r not in skip)


def sampleset_files(folder: str | os.PathLike) -> list[Path]:
    """Every file :func:`read_sampleset` may read in ``folder``: the images (any depth), the
    manifest, the mask and other reserved names, the .lp files; none when there is no folder."""
    folder = Path(folder)
    if folder.is_file():  # a field format's single file (btftorch.formats)
        return [folder]
    if not folder.is_dir():
        return []
    names = _image_files(folder, set()) + [n for n in RESERVED_NAMES + DILIGENT_FILES if (folder / n).is_file()]
    return sorted(folder / n for n in set(names)) + sorted(folder.glob("*.lp"))


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise BtfInputError(f"{where}: expected a number, got {value!r}")
    return float(value)


def manifest_entries(folder: Path) -> tuple[list[Entry], str, str, dict]:
    """Entries, color space, space and meta of ``folder/manifest.json``."""
    path = folder / MANIFEST_NAME
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BtfInputError(f"{path}: not valid JSON: {e}") from None
    if not isinstance(manifest, dict):
        raise BtfInputError(f"{path}: expected a JSON object at the top level")
    for key in ("format", "color_space", "space", "samples"):
        if key not in manifest:
            raise BtfInputError(f"{path}: missing key '{key}'")
    if manifest["format"] != MANIFEST_FORMAT:
        raise BtfInputError(f"{path}: key 'format' is {manifest['format']!r}, expected {MANIFEST_FORMAT!r}")
    if manifest["color_space"] not in COLOR_SPACES:
        raise BtfInputError(f"{path}: key 'color_space' must be one of {COLOR_SPACES}, got {manifest['color_space']!r}")
    if manifest["space"] not in SPACES:
        raise BtfInputError(f"{path}: key 'space' must be one of {SPACES}, got {manifest['space']!r}")
    meta = manifest.get("meta", {})
    if not isinstance(meta, dict):
        raise BtfInputError(f"{path}: key 'meta' must be an object")
    samples = manifest["samples"]
    if not isinstance(samples, list):
        raise BtfInputError(f"{path}: key 'samples' must be a list")
    entries = []
    listed: dict[str, int] = {}
    for i, sample in enumerate(samples):
        where = f"{path}: samples[{i}]"
        if not isinstance(sample, dict):
            raise BtfInputError(f"{where} must be an object")
        for key in ("file",) + CONFIG_KEYS:
            if key not in sample:
                raise BtfInputError(f"{where} has no key '{key}'")
        if not isinstance(sample["file"], str):
            raise BtfInputError(f"{where}: key 'file' must be a string")
        file = Path(sample["file"]).as_posix()
        if file in listed:
            raise BtfInputError(f"{where} lists '{sample['file']}' again (samples[{listed[file]}] lists it too)")
        listed[file] = i
        degrees = tuple(_number(sample[k], f"{where}.{k}") for k in CONFIG_KEYS)
        light = sample.get("light_intensity")
        if light is not None:
            if not isinstance(light, list) or len(light) != 3:
                raise BtfInputError(f"{where}: key 'light_intensity' must be a list [r, g, b]")
            light = tuple(_number(v, f"{where}.light_intensity") for v in light)
            if not all(math.isfinite(v) and v >= 0 for v in light):
                raise BtfInputError(f"{where}: key 'light_intensity' must be finite and non-negative")
        entries.append(Entry(sample["file"], degrees, light))
    return entries, manifest["color_space"], manifest["space"], meta


def _lp_entries(folder: Path, lp: Path, exclude: set[str]) -> list[Entry]:
    """Entries of a fixed-view RTI capture: ``lp`` lists ``name lx ly lz`` after a count line."""
    lines = [ln.strip() for ln in lp.read_text(encoding="utf-8", errors="replace").splitlines() if ln.strip()]
    if not lines:
        raise BtfInputError(f"{lp}: empty light-position file")
    try:
        count = int(lines[0])
    except ValueError:
        raise BtfInputError(f"{lp}: first line must be the number of images, got {lines[0]!r}") from None
    if count != len(lines) - 1:
        raise BtfInputError(f"{lp}: first line says {count} images but {len(lines) - 1} lines follow")
    names, vectors = [], []
    for number, line in enumerate(lines[1:], start=2):
        parts = line.rsplit(maxsplit=3)
        try:
            vector = [float(v) for v in parts[1:]]
        except ValueError:
            vector = []
        if len(parts) != 4 or len(vector) != 3 or not all(map(math.isfinite, vector)):
            raise BtfInputError(f"{lp}, line {number}: expected 'name lx ly lz', got {line!r}")
        if not (folder / parts[0]).is_file():
            raise BtfInputError(f"{lp}, line {number}: image '{parts[0]}' is not in {folder}")
        names.append(Path(parts[0]).as_posix())
        vectors.append(vector)
    unlisted = sorted(set(_image_files(folder, exclude)) - set(names))
    if unlisted:
        raise BtfInputError(f"{lp} does not list image '{unlisted[0]}' of {folder}")
    omega = torch.tensor(vectors, dtype=torch.float64)
    norms = omega.norm(dim=-1)
    if (norms == 0).any():
        raise BtfInputError(f"{lp}: image '{names[int(torch.argmax((norms == 0).int()))]}' has a zero light vector")
    theta, phi = angles(omega / norms[:, None])
    deg_t, deg_p = torch.rad2deg(theta).tolist(), torch.rad2deg(phi).tolist()
    return [Entry(n, (t, p, 0.0, 0.0)) for n, t, p in zip(names, deg_t, deg_p)]


#: The DiLiGenT photometric-stereo layout (Shi et al.), as that benchmark publishes it: image
#: names, unit light vectors (x right, y up, z toward the camera: the frame of CONVENTIONS),
#: RGB light intensities (optional), one line per image; the PNGs hold linear sensor values.
DILIGENT_NAMES, DILIGENT_LIGHTS, DILIGENT_INTENSITIES = "filenames.txt", "light_directions.txt", "light_intensities.txt"
#: ... and its ground-truth normals (R, G, B hold x, y, z; zero outside the object).
DILIGENT_NORMALS = "normal_gt.exr"
DILIGENT_FILES = (DILIGENT_NAMES, DILIGENT_LIGHTS, DILIGENT_INTENSITIES, DILIGENT_NORMALS)


def is_diligent(folder: str | os.PathLike) -> bool:
    """Whether a folder is in the DiLiGenT layout (its image list and light directions)."""
    return (Path(folder) / DILIGENT_NAMES).is_file() and (Path(folder) / DILIGENT_LIGHTS).is_file()


def _table(path: Path, columns: int, rows: int | None) -> list[list[float]]:
    """Rows of `columns` finite numbers, one a non-empty line; `rows` of them when given."""
    lines = [ln.split() for ln in path.read_text(encoding="utf-8", errors="replace").splitlines() if ln.strip()]
    table = []
    for number, parts in enumerate(lines, start=1):
        try:
            values = [float(v) for v in parts]
        except ValueError:
            values = []
        if len(values) != columns or not all(map(math.isfinite, values)):
            raise BtfInputError(f"{path}, line {number}: expected {columns} numbers, got {' '.join(parts)!r}")
        table.append(values)
    if rows is not None and len(table) != rows:
        raise BtfInputError(f"{path} has {len(table)} rows but {DILIGENT_NAMES} lists {rows} images")
    return table


def _diligent_entries(folder: Path) -> list[Entry]:
    """Entries of a DiLiGenT folder: fixed view (theta_v = 0), each image to be divided by its
    light's RGB intensity (unit white light after reading, as CONVENTIONS' radiometry)."""
    names = [ln.strip() for ln in (folder / DILIGENT_NAMES).read_text(encoding="utf-8").splitlines() if ln.strip()]
    if not names:
        raise BtfInputError(f"{folder / DILIGENT_NAMES}: no image names")
    for name in names:
        if not (folder / name).is_file():
            raise BtfInputError(f"{folder / DILIGENT_NAMES}: image '{name}' is not in {folder}")
    omega = torch.tensor(_table(folder / DILIGENT_LIGHTS, 3, len(names)), dtype=torch.float64)
    norms = omega.norm(dim=-1)
    if (norms == 0).any():
        raise BtfInputError(
            f"{folder / DILIGENT_LIGHTS}: image '{names[int((norms == 0).int().argmax())]}' has a zero light vector"
        )
    intensity_path = folder / DILIGENT_INTENSITIES
    intensities = _table(intensity_path, 3, len(names)) if intensity_path.is_file() else [None] * len(names)
    if any(i is not None and min(i) <= 0 for i in intensities):
        raise BtfInputError(f"{intensity_path}: light intensities must be positive")
    theta, phi = angles(omega / norms[:, None])
    return [
        Entry(n, (t, p, 0.0, 0.0), divide_by=None if i is None else tuple(i))
        for n, t, p, i in zip(names, torch.rad2deg(theta).tolist(), torch.rad2deg(phi).tolist(), intensities)
    ]


def named_entries(folder: Path, exclude: set[str]) -> list[Entry]:
    """Entries of angle-named files, recursively (``tv030_pv030/00008 tl000 ... pv030.jpg``)."""
    entries = []
    for rel in _image_files(folder, exclude):
        try:
            parsed = parse_angle_name(rel)
        except ValueError as e:
            raise BtfInputError(f"{folder}: cannot read angles from file name: {e}") from None
        if parsed is None:
            raise BtfInputError(
                f"{folder / rel}: file name names no angles (tokens tl, pl, tv, pv) and the folder "
                f"has no {MANIFEST_NAME} or .lp file"
            )
        entries.append(Entry(rel, tuple(parsed[k] for k in CONFIG_KEYS)))
    return entries


def read_mask(path: Path, size: tuple[int, int]) -> torch.Tensor:
    mask = (read_image(path, srgb=False) != 0).any(dim=0)
    if tuple(mask.shape) != size:
        raise BtfInputError(
            f"mask '{path}' is {mask.shape[1]} x {mask.shape[0]} (width x height) "
            f"but the images are {size[1]} x {size[0]}"
        )
    if not mask.any():
        raise BtfInputError(f"mask '{path}' marks no pixel valid (every value is 0)")
    return mask


def _clamp_to_horizon(entries: list[Entry], folder: Path) -> list[str]:
    """Lights less than HORIZON_TOLERANCE_DEG below the horizon, set to HORIZON_THETA_DEG in
    place; returns a warning for each."""
    warnings = []
    for entry in entries:
        theta_l = entry.degrees[0]
        if 90.0 <= theta_l < 90.0 + HORIZON_TOLERANCE_DEG:
            entry.degrees = (HORIZON_THETA_DEG, *entry.degrees[1:])
            warnings.append(
                f"{folder / entry.file}: light {theta_l - 90:.2f} deg below the horizon (theta_l "
                f"{theta_l:.2f}), taken as a calibration rounding: clamped to {HORIZON_THETA_DEG} deg"
            )
    return warnings


def direction_key(theta_deg: float, phi_deg: float) -> tuple[float, float, float]:
    """A direction as a rounded unit vector: equal for angles that name one direction
    (phi modulo 360, any phi at the pole)."""
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return tuple(round(v, 6) for v in (math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)))


def refuse_duplicates(entries: list[Entry], folder: Path) -> None:
    """Two files of one configuration would be two different answers to one question."""
    seen: dict[tuple, Entry] = {}
    for entry in entries:
        tl, pl, tv, pv = entry.degrees
        key = (direction_key(tl, pl), direction_key(tv, pv))
        if key in seen:
            first = seen[key]
            raise BtfInputError(
                f"{folder}: '{first.file}' and '{entry.file}' are the same configuration "
                f"(theta_l, phi_l, theta_v, phi_v = {', '.join(f'{a:g}' for a in first.degrees)} and "
                f"{', '.join(f'{a:g}' for a in entry.degrees)} degrees): keep one"
            )
        seen[key] = entry


@dataclass
class _Listing:
    """What a sample-set folder lists before any image is read."""

    entries: list[Entry]
    color_space: str | None
    space: str
    meta: dict
    mask_path: Path
    warnings: list[str]


def _list_sampleset(folder: Path, mask: str | os.PathLike | None) -> _Listing:
    """The samples of a folder in any of the three forms, their angles checked (see read_sampleset)."""
    if not folder.is_dir():
        raise BtfInputError(f"sample-set folder '{folder}' does not exist or is not a folder")
    mask_path = Path(mask) if mask is not None else folder / MASK_NAME
    # A mask given as an argument may lie in the folder under any name: it is not a sample.
    root, resolved = folder.resolve(), mask_path.resolve()
    exclude = {resolved.relative_to(root).as_posix()} if resolved.is_relative_to(root) else set()
    color_space, space, meta = None, "rectified", {}
    lps = sorted(folder.glob("*.lp"))
    if (folder / MANIFEST_NAME).is_file():
        entries, color_space, space, meta = manifest_entries(folder)
    elif is_diligent(folder):
        entries, color_space = _diligent_entries(folder), "linear"
    elif len(lps) > 1:
        raise BtfInputError(f"{folder}: expected one .lp file, found {', '.join(p.name for p in lps)}")
    elif lps:
        entries = sorted(_lp_entries(folder, lps[0], exclude), key=lambda e: e.file)
    else:
        entries = named_entries(folder, exclude)
    if not entries:
        raise BtfInputError(f"{folder}: no samples found (no images, {MANIFEST_NAME} or .lp file)")
    warnings = _clamp_to_horizon(entries, folder)
    for entry in entries:
        try:
            check_config_degrees(torch.tensor([entry.degrees], dtype=torch.float64), str(folder / entry.file))
        except ValueError as e:
            raise BtfInputError(str(e)) from None
    refuse_duplicates(entries, folder)
    return _Listing(entries, color_space, space, meta, mask_path, warnings)


def sampleset_shape(folder: str | os.PathLike, *, mask: str | os.PathLike | None = None) -> tuple[int, int, int]:
    """(samples, H, W) of a sample-set folder, from its listing and the first image's header:
    the folder checked as read_sampleset checks it, without reading the pixels."""
    listing = _list_sampleset(Path(folder), mask)
    return (len(listing.entries), *image_size(Path(folder) / listing.entries[0].file))


def manifest_samples(folder: str | os.PathLike) -> tuple[list[str], torch.Tensor]:
    """(files, configs (N, 4) radians) that a sample-set folder lists, as :func:`read_sampleset`
    reads them, without reading the images (a dense BTF need not fit in memory)."""
    entries = _list_sampleset(Path(folder), None).entries
    degrees = torch.tensor([e.degrees for e in entries], dtype=torch.float64)
    return [e.file for e in entries], torch.deg2rad(degrees)


def read_sampleset(folder: str | os.PathLike, *, mask: str | os.PathLike | None = None) -> SampleSet:
    """Read a sample-set folder in any of the three forms of CONVENTIONS.md, or DiLiGenT's.

    1. ``manifest.json`` present: it lists files, angles (degrees), light intensities, colour
       space and image space; it wins over file names.
    2. Otherwise the DiLiGenT layout (``filenames.txt``, ``light_directions.txt``, optional
       ``light_intensities.txt``): fixed view, PNGs of linear values, each image divided by
       its RGB light intensity; ``mask.png`` nonzero is the object.
    3. Otherwise one ``*.lp`` file: a fixed-view RTI capture (theta_v = phi_v = 0); light
       vectors (normalised here) give theta_l, phi_l.
    4. Otherwise angle-named image files, recursively (any token order, '_', ' ', '-').

    The formats of the field (Bonn and UTIA files) are read by :func:`btftorch.formats.read_capture`,
    which comes here for everything else.

    ``mask`` (a path) or ``folder/mask.png`` gives the valid pixels (nonzero = valid).
    Samples are in manifest order, otherwise sorted by relative path. PNG/JPEG/TIFF are
    decoded from sRGB unless the manifest says linear; EXR is linear. What is refused or
    clamped is in the module docstring; the warnings (lights clamped to the horizon) are
    logged and listed in ``meta["read_warnings"]``; ``meta["display_encoded"]`` is True where the
    values were decoded by the sRGB curve (JPEG and PNG unless a manifest says linear).
    Returns a :class:`SampleSet`: images (N, C, H, W) float32, configs (N, 4) radians.
    """
    folder = Path(folder)
    listing = _list_sampleset(folder, mask)
    entries, color_space, space, meta, mask_path = (
        listing.entries,
        listing.color_space,
        listing.space,
        listing.meta,
        listing.mask_path,
    )
    for warning in listing.warnings:
        log.warning("%s", warning)
    degrees = torch.tensor([e.degrees for e in entries], dtype=torch.float64)

    srgb = None if color_space is None else color_space == "srgb"
    images = None
    for i, entry in enumerate(entries):
        path = folder / entry.file
        image = read_any(path, srgb=srgb)
        if images is None:
            # Allocate once: a dense BTF is thousands of images.
            images = torch.empty((len(entries),) + tuple(image.shape), dtype=torch.float32)
        elif image.shape[0] != images.shape[1]:
            raise BtfInputError(
                f"'{path}' has {image.shape[0]} channel(s) but '{folder / entries[0].file}' has "
                f"{images.shape[1]}: all images of a sample set need the same channels"
            )
        elif image.shape[1:] != images.shape[2:]:
            raise BtfInputError(
                f"'{path}' is {image.shape[2]} x {image.shape[1]} (width x height) but "
                f"'{folder / entries[0].file}' is {images.shape[3]} x {images.shape[2]}"
            )
        if not torch.isfinite(image).all():
            raise BtfInputError(f"'{path}' has NaN or infinite pixel values")
        if entry.divide_by is not None:
            if image.shape[0] != 3:
                raise BtfInputError(
                    f"'{path}': an RGB light intensity needs an RGB image, got {image.shape[0]} channel(s)"
                )
            image = image / torch.tensor(entry.divide_by, dtype=torch.float32)[:, None, None]
        peak = float(image.abs().max())
        if peak > PIXEL_MAX:
            raise BtfInputError(
                f"'{path}' has a pixel value of magnitude {peak:g}, beyond {PIXEL_MAX:g} (the float16 "
                "range, far past any radiance relative to white): a corrupt or unscaled file"
            )
        images[i] = image

    # Values decoded by the sRGB curve passed through a camera's tone curve, which is rarely
    # that curve (btftorch.photometric.choose_response); linear files did not.
    if srgb or (srgb is None and all(Path(e.file).suffix.lower() in DISPLAY_ENCODED_EXTS for e in entries)):
        meta = {**meta, "display_encoded": True}
    lights = None
    if any(e.light is not None for e in entries):
        lights = torch.tensor([e.light or (1.0, 1.0, 1.0) for e in entries], dtype=torch.float32)
    valid = read_mask(mask_path, tuple(images.shape[2:])) if mask is not None or mask_path.is_file() else None
    return SampleSet(
        images=images,
        configs=torch.deg2rad(degrees),
        light_intensity=lights,
        mask=valid,
        space=space,
        files=[e.file for e in entries],
        meta={**meta, "read_warnings": listing.warnings} if listing.warnings else meta,
    )


def write_sampleset(
    folder: str | os.PathLike,
    samples: SampleSet,
    *,
    ext: str = "exr",
    bits: int = 16,
    meta: dict | None = None,
) -> None:
    """Write ``samples`` as a sample-set folder that :func:`read_sampleset` reads back.

    Each image goes to ``canonical_name(...)`` (degrees; phi taken modulo 360 in the name) in
    ``folder``; ``mask.png`` when ``samples.mask`` is set; then ``manifest.json``, last, with
    the angles in full precision. ``ext`` "exr" writes linear float32; "png"/"tif"/"tiff" write
    sRGB with ``bits`` (8 or 16); "jpg"/"jpeg" write sRGB with 8 bits. The manifest's meta is
    ``samples.meta`` plus the image size plus ``meta``. Two samples with the same name (same
    angles) raise ValueError before anything is written.
    """
    folder = Path(folder)
    ext = ext.lower().lstrip(".")
    suffix = f".{ext}"
    if suffix not in IMAGE_EXTS:
        raise BtfInputError(f"unknown sample-set image extension '{ext}' (use one of {', '.join(IMAGE_EXTS)})")
    if suffix in (".jpg", ".jpeg"):
        bits = 8
    names = sample_names(samples.configs, ext)
    for name, image in zip(names, samples.images):
        write_any(folder / name, image, bits=bits, srgb=True)
    if samples.mask is not None:
        write_image(folder / MASK_NAME, samples.mask[None].float(), bits=8, srgb=False)
    c, h, w = samples.images.shape[1:]
    write_manifest(
        folder,
        names,
        samples.configs,
        size=(c, h, w),
        space=samples.space,
        light_intensity=samples.light_intensity,
        meta={**samples.meta, **(meta or {})},
    )


def sample_names(configs: torch.Tensor, ext: str) -> list[str]:
    """The writer's canonical file names of configurations (N, 4) radians (phi modulo 360).

    Two configurations with the same name (same angles) raise ValueError.

    >>> sample_names(torch.deg2rad(torch.tensor([[45.0, 90, 0, 360]], dtype=torch.float64)), "exr")
    ['tl045_pl090_tv000_pv000.exr']
    """
    ext = ext.lower().lstrip(".")
    # Names from degrees rounded to 1e-9 so that 7.5 rad->deg->7.499999999 still reads "7.5".
    names = [
        canonical_name(round(tl, 9), round(pl % 360.0, 9), round(tv, 9), round(pv % 360.0, 9), ext)
        for tl, pl, tv, pv in torch.rad2deg(configs.double()).tolist()
    ]
    seen: dict[str, int] = {}
    for i, name in enumerate(names):
        if name in seen:
            raise ValueError(f"samples {seen[name]} and {i} have the same file name '{name}' (same angles)")
        seen[name] = i
    return names


def write_manifest(
    folder: str | os.PathLike,
    names: list[str],
    configs: torch.Tensor,
    *,
    size: tuple[int, int, int],
    space: str = "rectified",
    light_intensity: torch.Tensor | None = None,
    meta: dict | None = None,
) -> None:
    """``manifest.json`` of images already in ``folder`` (names, configs (N, 4) radians, size
    (C, H, W)); the colour space follows the files' extension. Written atomically."""
    entries = []
    for i, (name, row) in enumerate(zip(names, torch.rad2deg(configs.double()).tolist())):
        entry = {"file": name, **dict(zip(CONFIG_KEYS, map(float, row)))}
        if light_intensity is not None:
            entry["light_intensity"] = [float(v) for v in light_intensity[i]]
        entries.append(entry)
    c, h, w = size
    linear = all(Path(n).suffix.lower() in EXR_EXTS for n in names)
    manifest = {
        "format": MANIFEST_FORMAT,
        "color_space": "linear" if linear else "srgb",
        "space": space,
        "samples": entries,
        "meta": {"width": w, "height": h, "channels": c, **(meta or {})},
    }
    with atomic_write(Path(folder) / MANIFEST_NAME) as tmp:
        Path(tmp).write_text(json.dumps(manifest, indent=1), encoding="utf-8")


def merge_samplesets(folders: list[str | os.PathLike], out: str | os.PathLike) -> int:
    """Join sample-set folders with manifests (e.g. the shards of one BTF) into ``out``.

    The image files are copied as they are (no re-encoding) and one manifest lists them
    all, in the order of the folders; the first folder's meta is kept. Folders must agree
    in image size, channels, colour space and image space; a configuration present twice
    is an error. Returns the number of images.
    """
    out = Path(out)
    entries: list[dict] = []
    first: dict | None = None
    seen: dict[str, Path] = {}
    for folder in map(Path, folders):
        path = folder / MANIFEST_NAME
        if not path.is_file():
            raise BtfInputError(f"{folder}: no {MANIFEST_NAME}: not a finished sample set or BTF folder")
        manifest = json.loads(path.read_text(encoding="utf-8"))
        keys = ("color_space", "space")
        shape = tuple(manifest.get("meta", {}).get(k) for k in ("width", "height", "channels"))
        if first is None:
            first = manifest
        elif any(manifest.get(k) != first.get(k) for k in keys) or shape != tuple(
            first.get("meta", {}).get(k) for k in ("width", "height", "channels")
        ):
            raise BtfInputError(
                f"{folder}: its images (size, channels, colour or image space) differ from those of {folders[0]}"
            )
        for entry in manifest["samples"]:
            if entry["file"] in seen:
                raise BtfInputError(f"{entry['file']} is in both {seen[entry['file']]} and {folder}")
            seen[entry["file"]] = folder
            entries.append(entry)
    if first is None:
        raise BtfInputError("merge: no folders given")
    out.mkdir(parents=True, exist_ok=True)
    for entry in entries:
        source = seen[entry["file"]] / entry["file"]
        with atomic_write(out / entry["file"]) as tmp:
            shutil.copyfile(source, tmp)
    with atomic_write(out / MANIFEST_NAME) as tmp:
        Path(tmp).write_text(json.dumps({**first, "samples": entries}, indent=1), encoding="utf-8")
    return len(entries)
