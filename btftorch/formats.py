"""The BTF formats of the field, read into (and written from) a :class:`~btftorch.samplesets.SampleSet`.

- Bonn UBO2003 / ATRIUM zip archives (:func:`read_ubo2003_zip`): rectified JPEGs named by
  their angles, read straight from the archive.
- UTIA BTF folders (:func:`read_utia`): sRGB PNGs or CIE XYZ EXRs in per-view folders.
- Bonn UBO2014 ``.btf`` files: read by :mod:`btftorch.ubo2014`, written by :mod:`btftorch.dfmf`;
  dispatched to from here.
- The UBO2003 folder layout as output (:func:`write_ubo2003`), which read_sampleset reads back.

:func:`format_reader` and :func:`format_shape` tell a path's format. The UTIA naming and colour
spaces follow the database's data description (http://btf.utia.cas.cz/?data_des). Every user
mistake (missing, truncated or foreign file) raises :class:`~btftorch.errors.BtfInputError`
naming the file.
"""

from __future__ import annotations

import os
import re
import tempfile
import zipfile
import zlib
from collections.abc import Callable, Collection, Sequence
from pathlib import Path

import torch

from .conventions import CONFIG_KEYS, MASK_NAME, check_config_degrees, parse_angle_name
from .errors import BtfInputError
from .io import EXR_EXTS, IMAGE_EXTS, image_size, read_exr, read_exr_channels, read_image, write_image
from .samplesets import (
    MANIFEST_NAME,
    PIXEL_MAX,
    RESERVED_NAMES,
    Entry,
    SampleSet,
    direction_key,
    is_diligent,
    named_entries,
    read_mask,
    read_sampleset,
    refuse_duplicates,
    sampleset_shape,
)
from .ubo2014 import read_ubo2014_btf, read_ubo2014_header

# ----------------------------------------------------------------------------- shared


def _read_all(read: Callable[[str], torch.Tensor], names: list[str], where: Path) -> torch.Tensor:
    """``read(name)`` of every name into one (N, C, H, W) tensor, allocated once (a dense BTF is
    thousands of images); they must agree in shape, and be finite and within PIXEL_MAX (as
    read_sampleset asks of a folder)."""
    images = None
    for i, name in enumerate(names):
        image = read(name)
        if images is None:
            images = torch.empty((len(names), *image.shape), dtype=torch.float32)
        elif image.shape != images.shape[1:]:
            raise BtfInputError(
                f"{where}: '{name}' is {tuple(image.shape)} (channels, height, width) but "
                f"'{names[0]}' is {tuple(images.shape[1:])}: all images of a sample set need the same shape"
            )
        if not torch.isfinite(image).all() or float(image.abs().max()) > PIXEL_MAX:
            raise BtfInputError(f"{where}: '{name}' has NaN, infinite or out-of-range pixel values")
        images[i] = image
    return images


def _entry_degrees(entries: list[Entry]) -> torch.Tensor:
    return torch.tensor([e.degrees for e in entries], dtype=torch.float64)


def _check_entries(entries: list[Entry], where: Path) -> None:
    """Refuse angles outside their ranges and two images of one configuration."""
    try:
        check_config_degrees(_entry_degrees(entries), str(where))
    except ValueError as e:
        raise BtfInputError(str(e)) from None
    refuse_duplicates(entries, where)


# ----------------------------------------------------------------------------- UBO2003 zip

#: Members of an archive that are never samples: macOS resource forks and hidden files.
_JUNK = re.compile(r"(^|/)(__MACOSX/|\.)")


def _zip_entries(archive: zipfile.ZipFile, where: Path) -> list[Entry]:
    """Angle-named image members, sorted by name; other members are skipped (archives carry
    read-me files and previews), but a malformed angle name is an error."""
    entries = []
    for info in archive.infolist():
        name = info.filename
        if info.is_dir() or _JUNK.search(name) or Path(name).suffix.lower() not in IMAGE_EXTS:
            continue
        try:
            parsed = parse_angle_name(name)
        except ValueError as e:
            raise BtfInputError(f"{where}: cannot read angles from member name: {e}") from None
        if parsed is not None:
            entries.append(Entry(name, tuple(parsed[k] for k in CONFIG_KEYS)))
    if not entries:
        raise BtfInputError(f"{where}: no angle-named image in the archive (tokens tl, pl, tv, pv): not a UBO2003 BTF")
    _check_entries(entries, where)
    return sorted(entries, key=lambda e: e.file)


def _pick(entries: list[Entry], configs: torch.Tensor | Sequence, where: Path) -> list[Entry]:
    """The entries of the requested configurations (degrees), in the order asked."""
    by_key = {(direction_key(*e.degrees[:2]), direction_key(*e.degrees[2:])): e for e in entries}
    picked = []
    for tl, pl, tv, pv in torch.as_tensor(configs, dtype=torch.float64).reshape(-1, 4).tolist():
        entry = by_key.get((direction_key(tl, pl), direction_key(tv, pv)))
        if entry is None:
            raise BtfInputError(f"{where} has no image of configuration {tl:g}, {pl:g}, {tv:g}, {pv:g} (degrees)")
        picked.append(entry)
    return picked


def _decode_member(archive: zipfile.ZipFile, name: str, scratch: Path, where: Path) -> torch.Tensor:
    """One member as a linear image: OpenImageIO reads files only, so the bytes go to a
    scratch file first. JPEG/PNG/TIFF are sRGB-decoded, EXR (ATRIUM HDR) is linear."""
    try:
        data = archive.read(name)
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as e:
        raise BtfInputError(f"{where}: cannot read member '{name}' (truncated or corrupt archive?): {e}") from None
    suffix = Path(name).suffix.lower()
    tmp = scratch / f"member{suffix}"
    tmp.write_bytes(data)
    try:
        return read_exr(tmp) if suffix in EXR_EXTS else read_image(tmp, srgb=True)
    except BtfInputError:
        raise BtfInputError(f"{where}: cannot decode image member '{name}'") from None
    finally:
        tmp.unlink(missing_ok=True)


def _open_zip(path: Path) -> zipfile.ZipFile:
    if not path.is_file():
        raise BtfInputError(f"UBO2003 archive '{path}' does not exist")
    try:
        return zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise BtfInputError(f"'{path}' is not a readable zip archive: {e}") from None


def read_ubo2003_zip(path: str | os.PathLike, *, configs: torch.Tensor | Sequence | None = None) -> SampleSet:
    """Read a Bonn UBO2003 or ATRIUM BTF archive as distributed, without unpacking it.

    Members are angle-named images in any of the layouts of CONVENTIONS
    (``tv030_pv030/00008 tl000 pl000 tv030 pv030.jpg`` or ``tl015_pl000_tv000_pv000.jpg``),
    sRGB 8-bit (EXR members, as in ATRIUM HDR, are linear). Members that are not images or name
    no angles are skipped; an archive with no angle-named image is refused. A full UBO2003 BTF
    is 6561 images (5 GiB as float32 at 256 x 256): ``configs`` (M, 4) degrees reads only those
    configurations, in that order; otherwise all, sorted by member name.
    """
    path = Path(path)
    with _open_zip(path) as archive, tempfile.TemporaryDirectory(prefix="btftorch-zip-") as scratch:
        entries = _zip_entries(archive, path)
        if configs is not None:
            entries = _pick(entries, configs, path)
        names = [e.file for e in entries]
        images = _read_all(lambda name: _decode_member(archive, name, Path(scratch), path), names, path)
    return SampleSet(
        images=images,
        configs=torch.deg2rad(_entry_degrees(entries)),
        files=names,
        meta={"format": "ubo2003", "source": str(path)},
    )


# ----------------------------------------------------------------------------- UTIA

#: CIE XYZ (D65) -> linear RGB with sRGB / Rec. 709 primaries (IEC 61966-2-1), the matrix
#: derived from the primaries and the D65 white point (x, y) = (0.3127, 0.3290): D65 white
#: maps to (1, 1, 1).
XYZ_TO_LINEAR_SRGB = torch.tensor(
    [
        [3.2409699, -1.5373832, -0.4986108],
        [-0.9692436, 1.8759675, 0.0415551],
        [0.0556301, -0.2039770, 1.0569715],
    ],
    dtype=torch.float64,
)

#: UTIA's layout: per-view folders ``tvTTT_pvPPP/`` of ``tlTTT_plPPP_tvTTT_pvPPP.png|exr``.
_UTIA_FILE = re.compile(r"tv\d{3}_pv\d{3}/tl\d{3}_pl\d{3}_tv\d{3}_pv\d{3}\.(png|exr)", re.IGNORECASE)


def is_utia(folder: str | os.PathLike) -> bool:
    """Whether a folder is a UTIA BTF: no manifest, .lp file or DiLiGenT lists, and every image
    but the reserved names (mask.png) is ``tvTTT_pvPPP/tlTTT_plPPP_tvTTT_pvPPP.png`` or
    ``.exr`` (three-digit degrees, one folder per view, as the UTIA data description has it).
    The per-view folders tell it from a flat folder of canonical names, whose EXRs are linear
    RGB rather than XYZ."""
    folder = Path(folder)
    if not folder.is_dir() or (folder / MANIFEST_NAME).is_file() or any(folder.glob("*.lp")) or is_diligent(folder):
        return False
    images = [p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.suffix.lower() in IMAGE_EXTS]
    images = [r for r in images if r not in RESERVED_NAMES]
    return bool(images) and all(_UTIA_FILE.fullmatch(r) for r in images)


def _xyz_channels(found: Collection[str]) -> list[str] | None:
    """A UTIA EXR's X, Y, Z channels, or R, G, B holding X, Y, Z (how an RGB-only writer stores them)."""
    return next((list(names) for names in ("XYZ", "RGB") if all(c in found for c in names)), None)


def xyz_to_linear_srgb(xyz: torch.Tensor) -> torch.Tensor:
    """CIE XYZ (D65) images (..., 3, H, W) as linear sRGB-primaries RGB (:data:`XYZ_TO_LINEAR_SRGB`).

    >>> xyz_to_linear_srgb(torch.tensor([0.95047, 1.0, 1.08883])[:, None, None]).flatten().round(decimals=3)
    tensor([1., 1., 1.])
    """
    return torch.einsum("rx,...xhw->...rhw", XYZ_TO_LINEAR_SRGB.to(xyz.dtype), xyz)


def read_utia(folder: str | os.PathLike) -> SampleSet:
    """Read a UTIA BTF folder (the UTIA / Haindl-Filip BTF database, http://btf.utia.cas.cz).

    Layout as the database publishes it: one folder per view, ``tv000_pv000/``, holding
    ``tl000_pl000_tv000_pv000.png`` or ``.exr``: theta and phi of light and view in whole
    degrees. PNGs are sRGB 8-bit (decoded to linear); EXRs are CIE XYZ (D65), converted to
    linear RGB by :data:`XYZ_TO_LINEAR_SRGB`. Where light and camera would coincide the
    database moved the light slightly (its direction list gives where); the names, and so
    the configurations here, keep the nominal angles.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise BtfInputError(f"UTIA BTF folder '{folder}' does not exist or is not a folder")
    entries = named_entries(folder, set())
    if not entries:
        raise BtfInputError(f"{folder}: no images (tvTTT_pvPPP/tlTTT_plPPP_tvTTT_pvPPP.png or .exr)")
    _check_entries(entries, folder)

    def read(name: str) -> torch.Tensor:
        if Path(name).suffix.lower() in EXR_EXTS:
            return xyz_to_linear_srgb(read_exr_channels(folder / name, _xyz_channels, "X, Y, Z (or R, G, B)"))
        return read_image(folder / name, srgb=True)

    names = [e.file for e in entries]
    return SampleSet(
        images=_read_all(read, names, folder),
        configs=torch.deg2rad(_entry_degrees(entries)),
        files=names,
        meta={"format": "utia", "source": str(folder)},
    )


# ----------------------------------------------------------------------------- UBO2003 writer


def _ubo_angles(configs_deg: torch.Tensor) -> list[tuple[int, int, int, int]]:
    """Whole degrees as the layout names them: phi modulo 360, and 0 at the pole."""
    rows = []
    for tl, pl, tv, pv in configs_deg.tolist():
        tl, tv = round(tl), round(tv)
        pl, pv = round(pl) % 360 if tl else 0, round(pv) % 360 if tv else 0
        rows.append((tl, pl, tv, pv))
    return rows


def ubo2003_names(configs: torch.Tensor) -> list[str]:
    """UBO2003 file names of configurations (N, 4) radians: ``tvTTT_pvPPP/NNNNN tlTTT plPPP
    tvTTT pvPPP.jpg``. NNNNN numbers lights major, views minor over the distinct directions in
    (theta, phi) order: for the full 81 x 81 set, light index x 81 + view index, which is how
    the distributed names read (``tv030_pv030/00008 tl000 pl000 tv030 pv030.jpg``: light 0,
    view 8; an inference, the readers ignore the number). Configurations
    that round to one name raise BtfInputError.

    >>> ubo2003_names(torch.deg2rad(torch.tensor([[0.0, 0, 30, 30]], dtype=torch.float64)))
    ['tv030_pv030/00000 tl000 pl000 tv030 pv030.jpg']
    """
    angles = _ubo_angles(torch.rad2deg(configs.double()))
    try:
        check_config_degrees(torch.tensor(angles, dtype=torch.float64).reshape(-1, 4), "UBO2003 names")
    except ValueError as e:
        raise BtfInputError(str(e)) from None
    lights = sorted({a[:2] for a in angles})
    views = sorted({a[2:] for a in angles})
    light_rank, view_rank = {d: i for i, d in enumerate(lights)}, {d: i for i, d in enumerate(views)}
    names, seen = [], {}
    for i, (tl, pl, tv, pv) in enumerate(angles):
        number = light_rank[(tl, pl)] * len(views) + view_rank[(tv, pv)]
        name = f"tv{tv:03d}_pv{pv:03d}/{number:05d} tl{tl:03d} pl{pl:03d} tv{tv:03d} pv{pv:03d}.jpg"
        if (tl, pl, tv, pv) in seen:
            raise BtfInputError(
                f"samples {seen[(tl, pl, tv, pv)]} and {i} both round to '{name}': the UBO2003 layout names "
                "whole degrees only"
            )
        seen[(tl, pl, tv, pv)] = i
        names.append(name)
    return names


def write_ubo2003(folder: str | os.PathLike, samples: SampleSet) -> list[str]:
    """Write ``samples`` in the UBO2003 folder layout (:func:`ubo2003_names`), sRGB 8-bit JPEGs
    (values clamped to [0, 1]), each file atomically, plus ``mask.png`` when the set has a
    mask; read_sampleset reads the folder back. Returns the names written. Refused before
    anything is written: configurations that do not round to distinct names, camera-space
    images and per-image light intensities (the layout has no place for either).
    """
    if samples.space != "rectified":
        raise BtfInputError(f"{folder}: the UBO2003 layout holds rectified images, got space {samples.space!r}")
    if samples.light_intensity is not None and not torch.all(samples.light_intensity == 1):
        raise BtfInputError(f"{folder}: the UBO2003 layout has no place for per-image light intensities")
    if samples.images.shape[1] not in (1, 3):
        raise BtfInputError(f"{folder}: JPEG holds 1 or 3 channels, the images have {samples.images.shape[1]}")
    names = ubo2003_names(samples.configs)
    folder = Path(folder)
    for name, image in zip(names, samples.images):
        write_image(folder / name, image, bits=8, srgb=True)
    if samples.mask is not None:
        write_image(folder / MASK_NAME, samples.mask[None].float(), bits=8, srgb=False)
    return names


# ----------------------------------------------------------------------------- dispatch


def format_reader(path: str | os.PathLike) -> Callable[[Path], SampleSet] | None:
    """The reader of a field format by its path: a file (or missing path) ending in ``.zip``
    or ``.btf``, or a UTIA folder; None for the sample-set folders of CONVENTIONS (a folder
    keeps its reading whatever its name ends in)."""
    path = Path(path)
    if path.is_dir():
        return read_utia if is_utia(path) else None
    return {".zip": read_ubo2003_zip, ".btf": read_ubo2014_btf}.get(path.suffix.lower())


def format_shape(path: str | os.PathLike) -> tuple[int, int, int] | None:
    """(samples, H, W) of a field format without decoding its images (a checked option must
    not read a 5 GiB BTF): from the archive's listing and one member, the UBO2014 header, or
    the UTIA listing and one image's header; None for the sample-set folders of CONVENTIONS."""
    path = Path(path)
    reader = format_reader(path)
    if reader is None:
        return None
    if reader is read_ubo2014_btf:
        header = read_ubo2014_header(path)
        return len(header["lights"]) * len(header["views"]), header["height"], header["width"]
    if reader is read_utia:
        images = sorted(p for p in path.rglob("*") if p.suffix.lower() in IMAGE_EXTS and p.name not in RESERVED_NAMES)
        return (len(images), *image_size(images[0]))
    with _open_zip(path) as archive, tempfile.TemporaryDirectory(prefix="btftorch-zip-") as scratch:
        entries = _zip_entries(archive, path)
        first = _decode_member(archive, entries[0].file, Path(scratch), path)
    return (len(entries), *first.shape[-2:])


# ----------------------------------------------------------------------------- any capture


def read_capture(path: str | os.PathLike, *, mask: str | os.PathLike | None = None) -> SampleSet:
    """The samples at `path`: a field format by its reader (:func:`format_reader`), anything
    else as a sample-set folder (:func:`btftorch.samplesets.read_sampleset`, which states the
    checks). ``mask`` (a path) or ``path/mask.png`` gives the valid pixels (nonzero = valid)."""
    path = Path(path)
    reader = format_reader(path)
    if reader is None:
        return read_sampleset(path, mask=mask)
    samples = reader(path)
    mask_path = Path(mask) if mask is not None else path / MASK_NAME
    if mask is not None or mask_path.is_file():
        samples.mask = read_mask(mask_path, tuple(samples.images.shape[-2:]))
    return samples


def capture_shape(path: str | os.PathLike, *, mask: str | os.PathLike | None = None) -> tuple[int, int, int]:
    """(samples, H, W) of what :func:`read_capture` reads at `path`, without decoding its images."""
    shape = format_shape(path)
    return shape if shape is not None else sampleset_shape(path, mask=mask)
