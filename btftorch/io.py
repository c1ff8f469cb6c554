"""Reading and writing images, height/albedo maps and sample sets (../shared/CONVENTIONS.md).

In memory every image is linear radiance: a float32 torch tensor (C, H, W), or (N, C, H, W)
for a stack. On disk EXR is linear; PNG, JPEG and TIFF are sRGB-encoded unless a manifest
says linear. Every writer goes through :func:`atomic_write`, so a failure leaves no
half-written file. Every user mistake (missing or corrupt file, bad name, bad manifest)
raises :class:`~btftorch.errors.BtfInputError` naming the file or key.

A sample set is refused when a pixel is NaN, infinite or beyond :data:`PIXEL_MAX` in
magnitude (the float16 range: radiance relative to a white reference never comes near it, so
such a value is a corrupt or unscaled file, and it overflows the solver's squares), when two
files are one configuration, when a manifest lists a file twice, and when its mask marks no
pixel. A light up to :data:`HORIZON_TOLERANCE_DEG` below the horizon (a calibration rounding)
is clamped to :data:`HORIZON_THETA_DEG` with a warning; further below it is refused.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import secrets
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import OpenEXR
import OpenImageIO as oiio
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
from .errors import BtfInputError, BtfOutputError

EXR_EXTS = (".exr",)
OIIO_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
IMAGE_EXTS = EXR_EXTS + OIIO_EXTS
#: Files of a sample-set folder that are not samples.
RESERVED_NAMES = (MASK_NAME, MANIFEST_NAME, HEIGHT_NAME, ALBEDO_NAME)
SPACES = ("rectified", "camera")
COLOR_SPACES = ("linear", "srgb")
HALF_MAX = 65504.0
#: The largest pixel magnitude a sample set may hold (see the module docstring).
PIXEL_MAX = HALF_MAX
#: A light at most this far below the horizon (degrees) is taken as a calibration rounding.
HORIZON_TOLERANCE_DEG = 0.5
#: ... and clamped to this elevation from the normal: above the horizon, as the renderer and
#: the solver need (theta < 90), within the tolerance of where it was measured.
HORIZON_THETA_DEG = 89.9

log = logging.getLogger(__name__)

_EXR_CHANNELS = {1: ("Y",), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}


# ----------------------------------------------------------------------------- atomic write


#: atomic_write's temporaries: hidden, and ending in no image extension, so that no glob of
#: the outputs (``*``, ``*.exr``) sees a half-written file a killed writer left.
_TEMPORARY = re.compile(r"\..+\.tmp-\d+-[0-9a-f]{8}")


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[str]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` when the body succeeds.

    The temporary (``.name.exr.tmp-<pid>-<rand>``) is hidden and has no image extension, so
    a writer must take the format from ``path``. Parent folders are created. On any exception
    the temporary is removed and the exception propagates, an OSError (a read-only or full
    disk) as a BtfOutputError naming ``path``; ``path`` is left as it was.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        yield str(tmp)
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        if isinstance(err, OSError) and not isinstance(err, BtfOutputError):
            other = err.filename if err.filename not in (None, str(tmp), str(path)) else None
            raise BtfOutputError(
                f"cannot write '{path}': {err.strerror or err}" + (f" ({other})" if other else "")
            ) from err
        raise


def is_temporary(name: str) -> bool:
    """Whether a file name is one of atomic_write's temporaries."""
    return _TEMPORARY.fullmatch(name) is not None


def remove_temporaries(folder: str | os.PathLike) -> int:
    """Remove the temporaries of killed writers below ``folder``; returns how many there were."""
    stale = [p for p in Path(folder).rglob(".*.tmp-*") if is_temporary(p.name) and p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return len(stale)


# ----------------------------------------------------------------------------- colour


def srgb_to_linear(x: torch.Tensor) -> torch.Tensor:
    """Decode sRGB values in [0, 1] to linear (the exact piecewise sRGB curve), any shape."""
    return torch.where(x <= 0.04045, x / 12.92, ((x.clamp(min=0.04045) + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: torch.Tensor) -> torch.Tensor:
    """Encode linear values in [0, 1] to sRGB (the exact piecewise sRGB curve), any shape."""
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp(min=0.0031308) ** (1 / 2.4) - 0.055)


# ----------------------------------------------------------------------------- EXR


def _to_hwc(image: torch.Tensor, what: str) -> np.ndarray:
    """(C, H, W) tensor with 1 to 4 channels -> contiguous float32 numpy array (H, W, C)."""
    image = torch.as_tensor(image).detach().cpu()
    if image.ndim != 3 or not 1 <= image.shape[0] <= 4:
        raise ValueError(f"{what}: expected an image (C, H, W) with 1 to 4 channels, got {tuple(image.shape)}")
    return np.ascontiguousarray(image.permute(1, 2, 0).numpy(), dtype=np.float32)


def _check_exists(path: Path, what: str) -> None:
    if not path.is_file():
        raise BtfInputError(f"{what} '{path}' does not exist")


def write_exr(path: str | os.PathLike, image: torch.Tensor, *, half: bool = False) -> None:
    """Write a linear image (C, H, W), C in {1, 3, 4}, to an EXR file.

    Channels: 1 -> Y, 3 -> R, G, B, 4 -> R, G, B, A. Pixels are float32, or float16 with
    ``half=True``; values beyond the half range (|x| > 65504) raise ValueError rather than
    being written as inf.
    """
    hwc = _to_hwc(image, str(path))
    names = _EXR_CHANNELS.get(hwc.shape[2])
    if names is None:
        raise ValueError(f"{path}: EXR images need 1, 3 or 4 channels, got {hwc.shape[2]}")
    if half:
        peak = float(np.abs(hwc).max(initial=0.0))
        if peak > HALF_MAX:
            raise ValueError(f"{path}: value {peak:g} overflows half precision (max {HALF_MAX:g}); write float32")
        hwc = hwc.astype(np.float16)
    # Each channel its own contiguous array: OpenEXR writes strided views wrongly, silently.
    channels = {name: np.ascontiguousarray(hwc[:, :, i]) for i, name in enumerate(names)}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_write(path) as tmp, OpenEXR.File(header, channels) as exr:
        try:
            exr.write(tmp)
        except RuntimeError as e:  # how OpenEXR says a write failed (a full disk, a missing folder)
            raise OSError(str(e)) from None


def read_exr(path: str | os.PathLike) -> torch.Tensor:
    """Read an EXR file as a linear float32 tensor (C, H, W).

    Y -> 1 channel; R, G, B (and A) -> 3 (4) channels; a file with one channel of another
    name gives that channel. Other channels are ignored.
    """
    path = Path(path)
    _check_exists(path, "EXR file")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            found = exr.channels()
            if all(c in found for c in "RGB"):
                names = ["R", "G", "B"] + (["A"] if "A" in found else [])
            elif "Y" in found or len(found) == 1:
                names = ["Y" if "Y" in found else next(iter(found))]
            else:
                raise BtfInputError(f"EXR file '{path}': no Y or R, G, B channels (has {', '.join(sorted(found))})")
            # Copy inside the block: the arrays are freed with the file.
            planes = [np.array(found[n].pixels, dtype=np.float32) for n in names]
    except BtfInputError:
        raise
    except (RuntimeError, ValueError) as e:
        # A truncated file opens but has no readable part: OpenEXR says so with a ValueError.
        raise BtfInputError(f"cannot read EXR file '{path}' (truncated or corrupt?): {e}") from None
    return torch.from_numpy(np.stack(planes))


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(H, W) of an image file from its header, without reading the pixels."""
    path = Path(path)
    _check_exists(path, "image")
    if _extension(path) in EXR_EXTS:
        try:
            with OpenEXR.File(str(path), header_only=True) as exr:
                (x0, y0), (x1, y1) = exr.header()["dataWindow"]
        except (RuntimeError, ValueError) as e:
            raise BtfInputError(f"cannot read EXR file '{path}' (truncated or corrupt?): {e}") from None
        return int(y1 - y0 + 1), int(x1 - x0 + 1)
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise BtfInputError(f"cannot read image '{path}': {oiio.geterror()}")
    spec = inp.spec()
    inp.close()
    return spec.height, spec.width


# ----------------------------------------------------------------------------- PNG, JPEG, TIFF


def write_image(path: str | os.PathLike, image: torch.Tensor, *, bits: int = 8, srgb: bool = True) -> None:
    """Write a linear image (C, H, W), 1 to 4 channels, as PNG, JPEG or TIFF (by extension).

    Values are clamped to [0, 1], sRGB-encoded when ``srgb`` (every channel), and quantised
    to ``bits`` (8 or 16; JPEG holds 8 only). Raises BtfOutputError (an OSError) when the
    library fails.
    """
    if bits not in (8, 16):
        raise ValueError(f"{path}: bits must be 8 or 16, got {bits}")
    if bits != 8 and Path(path).suffix.lower() in (".jpg", ".jpeg"):
        raise ValueError(f"{path}: JPEG holds 8 bits only, got bits={bits}")
    x = torch.as_tensor(image).detach().cpu().float().clamp(0.0, 1.0)
    if srgb:
        x = linear_to_srgb(x)
    hwc = _to_hwc(x, str(path))
    dtype, fmt = (np.uint8, oiio.UINT8) if bits == 8 else (np.uint16, oiio.UINT16)
    pixels = np.ascontiguousarray(np.rint(hwc * np.iinfo(dtype).max).astype(dtype))
    h, w, c = pixels.shape
    with atomic_write(path) as tmp:
        out = oiio.ImageOutput.create(Path(path).suffix.lstrip("."))  # the temporary has no extension
        if out is None:
            raise OSError(f"OpenImageIO: {oiio.geterror()}")
        if not out.open(tmp, oiio.ImageSpec(w, h, c, fmt)):
            raise OSError(f"OpenImageIO: {out.geterror()}")
        ok = out.write_image(pixels)
        ok = out.close() and ok
        error = out.geterror()
        # A full disk shows only at close, as an error; TIFF reports a harmless one there too
        # (its Exif directory), so the file decides: it must read back.
        if not ok or (error and not _reads_back(tmp)):
            raise OSError(f"OpenImageIO: {error}")


def _reads_back(path: str) -> bool:
    inp = oiio.ImageInput.open(path)
    if inp is None:
        return False
    pixels = inp.read_image()
    inp.close()
    return pixels is not None


def read_image(path: str | os.PathLike, *, srgb: bool | None = None) -> torch.Tensor:
    """Read a PNG, JPEG or TIFF file as a float32 tensor (C, H, W), values in [0, 1].

    ``srgb=True`` decodes sRGB to linear (every channel), ``False`` keeps the stored values;
    ``None`` (the convention) decodes integer files (8/16 bit) and keeps floating-point TIFFs,
    which hold linear values.
    """
    path = Path(path)
    _check_exists(path, "image")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise BtfInputError(f"cannot read image '{path}': {oiio.geterror()}")
    is_float = inp.spec().format.basetype in (oiio.FLOAT, oiio.HALF, oiio.DOUBLE)
    pixels = inp.read_image(oiio.FLOAT)  # integers scaled to [0, 1]
    error = inp.geterror()
    inp.close()
    if pixels is None:
        raise BtfInputError(f"cannot read image '{path}': {error}")
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    image = torch.from_numpy(np.ascontiguousarray(pixels.transpose(2, 0, 1), dtype=np.float32))
    if srgb or (srgb is None and not is_float):
        image = srgb_to_linear(image)
    return image


def _extension(path: str | os.PathLike) -> str:
    ext = Path(path).suffix.lower()
    if ext not in IMAGE_EXTS:
        raise BtfInputError(f"'{path}': unknown image extension '{ext}' (use one of {', '.join(IMAGE_EXTS)})")
    return ext


def read_any(path: str | os.PathLike, *, srgb: bool | None = None) -> torch.Tensor:
    """Read any supported image (C, H, W) as linear float32; EXR is always linear, ``srgb``
    applies to PNG/JPEG/TIFF as in :func:`read_image`."""
    if _extension(path) in EXR_EXTS:
        return read_exr(path)
    return read_image(path, srgb=srgb)


def write_any(
    path: str | os.PathLike, image: torch.Tensor, *, bits: int = 8, srgb: bool = True, half: bool = False
) -> None:
    """Write a linear image (C, H, W) by extension: EXR (linear, ``half``) or PNG/JPEG/TIFF
    (``bits``, ``srgb``)."""
    if _extension(path) in EXR_EXTS:
        write_exr(path, image, half=half)
    else:
        write_image(path, image, bits=bits, srgb=srgb)


# ----------------------------------------------------------------------------- height, albedo


def write_height(path: str | os.PathLike, height: torch.Tensor) -> None:
    """Write a height map (H, W), in texel widths, as a one-channel (Y) float32 EXR."""
    write_exr(path, torch.as_tensor(height)[None])


def read_height(path: str | os.PathLike) -> torch.Tensor:
    """Read a height map (H, W) float32 from a one-channel EXR."""
    image = read_exr(path)
    if image.shape[0] != 1:
        raise BtfInputError(f"height map '{path}' must have one channel (Y), has {image.shape[0]}")
    return image[0]


def write_albedo(path: str | os.PathLike, albedo: torch.Tensor) -> None:
    """Write an albedo map (3, H, W), linear, as an RGB float32 EXR."""
    write_exr(path, albedo)


def read_albedo(path: str | os.PathLike) -> torch.Tensor:
    """Read an albedo map (3, H, W) float32 from an RGB EXR."""
    image = read_exr(path)
    if image.shape[0] != 3:
        raise BtfInputError(f"albedo map '{path}' must have R, G, B channels, has {image.shape[0]} channel(s)")
    return image


# ----------------------------------------------------------------------------- sample sets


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
class _Entry:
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
    if not folder.is_dir():
        return []
    names = _image_files(folder, set()) + [n for n in RESERVED_NAMES + DILIGENT_FILES if (folder / n).is_file()]
    return sorted(folder / n for n in set(names)) + sorted(folder.glob("*.lp"))


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise BtfInputError(f"{where}: expected a number, got {value!r}")
    return float(value)


def _manifest_entries(folder: Path) -> tuple[list[_Entry], str, str, dict]:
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
        entries.append(_Entry(sample["file"], degrees, light))
    return entries, manifest["color_space"], manifest["space"], meta


def _lp_entries(folder: Path, lp: Path, exclude: set[str]) -> list[_Entry]:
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
    return [_Entry(n, (t, p, 0.0, 0.0)) for n, t, p in zip(names, deg_t, deg_p)]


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


def _diligent_entries(folder: Path) -> list[_Entry]:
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
        _Entry(n, (t, p, 0.0, 0.0), divide_by=None if i is None else tuple(i))
        for n, t, p, i in zip(names, torch.rad2deg(theta).tolist(), torch.rad2deg(phi).tolist(), intensities)
    ]


def read_normal_map(path: str | os.PathLike) -> torch.Tensor:
    """Unit normals (3, H, W) from an RGB EXR (R, G, B = x, y, z in the frame of CONVENTIONS);
    texels of zero length (outside an object) stay zero."""
    normals = read_exr(path)
    if normals.shape[0] < 3:
        raise BtfInputError(f"normal map '{path}' needs R, G, B channels (x, y, z), has {normals.shape[0]}")
    normals = normals[:3]
    length = normals.norm(dim=0, keepdim=True)
    return torch.where(length > 0, normals / length.clamp_min(1e-12), normals)


def _named_entries(folder: Path, exclude: set[str]) -> list[_Entry]:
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
        entries.append(_Entry(rel, tuple(parsed[k] for k in CONFIG_KEYS)))
    return entries


def _read_mask(path: Path, size: tuple[int, int]) -> torch.Tensor:
    mask = (read_image(path, srgb=False) != 0).any(dim=0)
    if tuple(mask.shape) != size:
        raise BtfInputError(
            f"mask '{path}' is {mask.shape[1]} x {mask.shape[0]} (width x height) "
            f"but the images are {size[1]} x {size[0]}"
        )
    if not mask.any():
        raise BtfInputError(f"mask '{path}' marks no pixel valid (every value is 0)")
    return mask


def _clamp_to_horizon(entries: list[_Entry], folder: Path) -> list[str]:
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


def _direction_key(theta_deg: float, phi_deg: float) -> tuple[float, float, float]:
    """A direction as a rounded unit vector: equal for angles that name one direction
    (phi modulo 360, any phi at the pole)."""
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return tuple(round(v, 6) for v in (math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)))


def _refuse_duplicates(entries: list[_Entry], folder: Path) -> None:
    """Two files of one configuration would be two different answers to one question."""
    seen: dict[tuple, _Entry] = {}
    for entry in entries:
        tl, pl, tv, pv = entry.degrees
        key = (_direction_key(tl, pl), _direction_key(tv, pv))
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

    entries: list[_Entry]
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
        entries, color_space, space, meta = _manifest_entries(folder)
    elif is_diligent(folder):
        entries, color_space = _diligent_entries(folder), "linear"
    elif len(lps) > 1:
        raise BtfInputError(f"{folder}: expected one .lp file, found {', '.join(p.name for p in lps)}")
    elif lps:
        entries = sorted(_lp_entries(folder, lps[0], exclude), key=lambda e: e.file)
    else:
        entries = _named_entries(folder, exclude)
    if not entries:
        raise BtfInputError(f"{folder}: no samples found (no images, {MANIFEST_NAME} or .lp file)")
    warnings = _clamp_to_horizon(entries, folder)
    for entry in entries:
        try:
            check_config_degrees(torch.tensor([entry.degrees], dtype=torch.float64), str(folder / entry.file))
        except ValueError as e:
            raise BtfInputError(str(e)) from None
    _refuse_duplicates(entries, folder)
    return _Listing(entries, color_space, space, meta, mask_path, warnings)


def sampleset_shape(folder: str | os.PathLike, *, mask: str | os.PathLike | None = None) -> tuple[int, int, int]:
    """(samples, H, W) of a sample-set folder, from its listing and the first image's header:
    the folder checked as read_sampleset checks it, without reading the pixels."""
    listing = _list_sampleset(Path(folder), mask)
    return (len(listing.entries), *image_size(Path(folder) / listing.entries[0].file))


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

    ``mask`` (a path) or ``folder/mask.png`` gives the valid pixels (nonzero = valid).
    Samples are in manifest order, otherwise sorted by relative path. PNG/JPEG/TIFF are
    decoded from sRGB unless the manifest says linear; EXR is linear. What is refused or
    clamped is in the module docstring; the warnings (lights clamped to the horizon) are
    logged and listed in ``meta["read_warnings"]``.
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

    lights = None
    if any(e.light is not None for e in entries):
        lights = torch.tensor([e.light or (1.0, 1.0, 1.0) for e in entries], dtype=torch.float32)
    valid = _read_mask(mask_path, tuple(images.shape[2:])) if mask is not None or mask_path.is_file() else None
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


# ----------------------------------------------------------------------------- normal maps


def encode_normals(normals: torch.Tensor) -> torch.Tensor:
    """Unit normals (3, H, W) in the frame of CONVENTIONS as the tangent-space picture material
    tools read: 0.5 + 0.5 n per channel (R = x right, G = y up, B = z out), values in [0, 1]."""
    return (0.5 + 0.5 * normals).clamp(0, 1)


def decode_normals(encoded: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`encode_normals`, renormalised (8 or 16 bits round the values)."""
    normals = 2 * encoded[:3] - 1
    return normals / normals.norm(dim=0, keepdim=True).clamp_min(1e-12)


def write_normal_maps(folder: str | os.PathLike, normals: torch.Tensor, *, stem: str = "normals") -> None:
    """``stem.exr`` (unit normals, float32, R, G, B = x, y, z) and ``stem.png`` (the 16-bit
    tangent-space encoding of :func:`encode_normals`, no sRGB curve) in ``folder``."""
    write_exr(Path(folder) / f"{stem}.exr", normals)
    write_image(Path(folder) / f"{stem}.png", encode_normals(normals), bits=16, srgb=False)
