"""Reading and writing images, height/albedo maps and normal maps (docs/CONVENTIONS.md).

In memory every image is linear radiance: a float32 torch tensor (C, H, W), or (N, C, H, W)
for a stack. On disk EXR is linear; PNG, JPEG and TIFF are sRGB-encoded unless a manifest
says linear. Every writer goes through :func:`atomic_write`, so a failure leaves no
half-written file. Every user mistake (missing or corrupt file, bad name) raises
:class:`~btftorch.errors.BtfInputError` naming the file. Sample-set folders (images with
their light and view directions) are read and written by :mod:`btftorch.samplesets`.
"""

from __future__ import annotations

import contextlib
import csv
import io
import logging
import math
import os
import re
import secrets
from collections.abc import Callable, Collection, Iterator
from pathlib import Path

import numpy as np
import OpenEXR
import OpenImageIO as oiio
import torch

from .errors import BtfInputError, BtfOutputError

EXR_EXTS = (".exr",)
OIIO_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
IMAGE_EXTS = EXR_EXTS + OIIO_EXTS
HALF_MAX = 65504.0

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


def write_exr(path: str | os.PathLike, image: torch.Tensor, *, half: bool = False, compress: bool = True) -> None:
    """Write a linear image (C, H, W), C in {1, 3, 4}, to an EXR file.

    Channels: 1 -> Y, 3 -> R, G, B, 4 -> R, G, B, A. Pixels are float32, or float16 with
    ``half=True``; values beyond the half range (|x| > 65504) raise ValueError rather than
    being written as inf. ``compress``: ZIP (lossless), else stored uncompressed.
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
    compression = OpenEXR.ZIP_COMPRESSION if compress else OpenEXR.NO_COMPRESSION
    header = {"compression": compression, "type": OpenEXR.scanlineimage}
    with atomic_write(path) as tmp, OpenEXR.File(header, channels) as exr:
        try:
            exr.write(tmp)
        except RuntimeError as e:  # how OpenEXR says a write failed (a full disk, a missing folder)
            raise OSError(str(e)) from None


def _rgb_or_y(found: Collection[str]) -> list[str] | None:
    if all(c in found for c in "RGB"):
        return ["R", "G", "B"] + (["A"] if "A" in found else [])
    if "Y" in found or len(found) == 1:
        return ["Y" if "Y" in found else next(iter(found))]
    return None


def read_exr(path: str | os.PathLike) -> torch.Tensor:
    """Read an EXR file as a linear float32 tensor (C, H, W).

    Y -> 1 channel; R, G, B (and A) -> 3 (4) channels; a file with one channel of another
    name gives that channel. Other channels are ignored.
    """
    return read_exr_channels(path, _rgb_or_y, "Y or R, G, B")


def read_exr_channels(
    path: str | os.PathLike, choose: Callable[[Collection[str]], list[str] | None], wanted: str
) -> torch.Tensor:
    """The EXR channels ``choose(the file's channel names)`` names, in its order, as float32
    (C, H, W); where it names none (None) the file is refused as having no ``wanted`` channels."""
    path = Path(path)
    _check_exists(path, "EXR file")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            found = exr.channels()
            names = choose(found)
            if names is None:
                raise BtfInputError(f"EXR file '{path}': no {wanted} channels (has {', '.join(sorted(found))})")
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
    """Read a height map (H, W) float32 from a one-channel image: EXR, PNG, TIFF (or JPEG).

    EXR and floating-point TIFF hold heights as they are. Integer files (8- or 16-bit PNG,
    TIFF) hold no unit of their own, so they are mapped to [0, 1] by the type's maximum (65535
    -> 1.0): the "unit value", which a scale (texels per unit value) turns into texel widths.
    Height is data, not colour: no sRGB curve. A multi-channel image is refused.
    """
    image = read_any(path, srgb=False)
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


# ----------------------------------------------------------------------------- normal maps


def read_normal_map(path: str | os.PathLike) -> torch.Tensor:
    """Unit normals (3, H, W) from an RGB EXR (R, G, B = x, y, z in the frame of CONVENTIONS);
    texels of zero length (outside an object) stay zero."""
    normals = read_exr(path)
    if normals.shape[0] < 3:
        raise BtfInputError(f"normal map '{path}' needs R, G, B channels (x, y, z), has {normals.shape[0]}")
    normals = normals[:3]
    length = normals.norm(dim=0, keepdim=True)
    return torch.where(length > 0, normals / length.clamp_min(1e-12), normals)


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


# ----------------------------------------------------------------------------- tables


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` atomically."""
    with atomic_write(path) as tmp:
        Path(tmp).write_bytes(data)


def _cell(v):
    if not isinstance(v, float):
        return v
    if math.isnan(v):
        return "nan"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return f"{v:.6g}"


def write_csv(path: str | os.PathLike, fields: list[str], rows: list[dict]) -> None:
    """rows as CSV with the columns `fields` (missing keys empty, floats to 6 digits)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: _cell(r.get(k, "")) for k in fields})
    write_bytes(path, buf.getvalue().encode())
