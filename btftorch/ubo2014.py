"""The Bonn UBO2014 ``.btf`` file read into a :class:`~btftorch.samplesets.SampleSet`.

The factorised DFMF, FMF and PVF variants are reconstructed to images (all, or chosen lights
and views: :func:`read_ubo2014_header` gives the sampling); the uncompressed BDI variant is
refused. A DFMF file also gives one image or one texel (:func:`read_ubo2014_image`,
:func:`read_ubo2014_texel`) from the memory-mapped file, without decoding the rest.

The binary layout follows the Bonn group's btflib (MATLAB, github.com/cgbonn/btflib:
``read_common_header.m``, ``read_ubo_dfmf.m``, ``read_ubo_fmf.m``, ``read_ubo_pvf.m``,
``decode_*_texture.m``, ``undecorrelate.m``), cross-checked against S. Merzbach's Python reader
(github.com/smerzbach/pysmtb, ``pysmtb/btf.py``) and Z. Velinov's C++ reader
(github.com/zeroeffects/btf, ``btf.hh``). A missing, truncated or foreign file raises
:class:`~btftorch.errors.BtfInputError` naming it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .errors import BtfInputError
from .samplesets import PIXEL_MAX, SampleSet

#: btflib's signatures (``ubo_btf_signatures.m``): variant, and whether an FMF has the
#: extended header (version byte, dynamic-range reduction, height map).
UBO2014_SIGNATURES = {
    "!DFMF08FCR": ("DFMF", False),
    "!FMF12FCER": ("FMF", True),
    "!FMF06FCR": ("FMF", False),
    "!FMF06FC": ("FMF", False),
    "!PVF06FCR": ("PVF", False),
    "!PVF06FC": ("PVF", False),
    "!BDIF06R2!": ("BDI", False),
}
#: The magic number after the signature of a legacy PVF (no meta-data block).
_PVF_LEGACY_MAGIC = 301074
#: btflib's offset for logarithmic data: log(x + eps) is stored (not in the file).
DRR_EPS = 1e-5
#: A scalar's size in bytes, as the file gives it before a matrix, to its numpy type.
_SCALAR_TYPES = {2: "<f2", 4: "<f4", 8: "<f8"}
#: The fixed size of each text field of the meta-data block (setup, sensor, light source).
META_TEXT_BYTES = 80
#: btflib's colour models (``undecorrelate.m``): how a file's channels map to RGB. FMF and PVF
#: files have none, which reads as RGB.
COLOR_MODEL_RGB = 0
_COLOR_MODEL_YUV = 1
COLOR_MODEL_PCA = 3  # row vectors times the file's matrix, plus its mean
_COLOR_MODEL_YCOCG = 4
_COLOR_MODEL_LOG_Y = 9  # log(Y), U, V
_COLOR_MODEL_LOG_YUV = 10  # log Y, log |U|, log |V|
_COLOR_MODEL_LOG_Y_RATIOS = 11  # log Y, U / Y, V / Y
_COLOR_MODEL_LOG_RGB = 12
_YUV_TO_RGB = torch.tensor([[1, 0, 1.13983], [1, -0.39465, -0.5806], [1, 2.03211, 0]])
_YCOCG_TO_RGB = torch.tensor([[1.0, 1, -1], [1, 0, 1], [1, -1, -1]])


class _Reader:
    """Sequential little-endian reads from a memory-mapped file: a read past the end (a
    truncated file) raises BtfInputError naming it."""

    def __init__(self, path: Path) -> None:
        self.path, self.pos = path, 0
        self.size = path.stat().st_size
        self.data = np.memmap(path, dtype=np.uint8, mode="r") if self.size else np.zeros(0, np.uint8)

    def array(self, dtype: str, count: int) -> np.ndarray:
        """A view (no copy) of the next ``count`` scalars."""
        nbytes = np.dtype(dtype).itemsize * count
        if self.pos + nbytes > self.size:
            raise BtfInputError(f"UBO2014 BTF '{self.path}' ends early (truncated?): {self.size} bytes")
        out = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos)
        self.pos += nbytes
        return out

    def scalar(self, dtype: str) -> int | float:
        return self.array(dtype, 1)[0].item()

    def text(self, count: int) -> str:
        return self.array("u1", count).tobytes().split(b"\0")[0].decode("latin-1").strip()

    def matrix(self, dtype: str, rows: int, cols: int) -> np.ndarray:
        """A row-major matrix, as a view."""
        return self.array(dtype, rows * cols).reshape(rows, cols)

    def scalar_type(self) -> str:
        size = self.scalar("u1")
        if size not in _SCALAR_TYPES:
            raise BtfInputError(f"UBO2014 BTF '{self.path}': unknown scalar size {size} at byte {self.pos - 1}")
        return _SCALAR_TYPES[size]


def _float(array: np.ndarray) -> torch.Tensor:
    """float32 copy of a view of the map (views may be unaligned and are read-only)."""
    return torch.from_numpy(array.astype(np.float32))


@dataclass
class _Header:
    """What a UBO2014 file says before its data: sampling (radians), size, flags."""

    variant: str
    signature: str
    extended: bool  # an FMF with the extended header
    lights: torch.Tensor  # (nL, 2) theta, phi
    views: torch.Tensor  # (nV, 2)
    width: int
    height: int
    channels: int = 3
    cosine_flag: bool = False
    legacy: bool = False  # a PVF of the old layout: its component and slot counts already read
    meta: dict = field(default_factory=dict)


def _signature(reader: _Reader) -> tuple[str, str, bool]:
    """(signature, variant, extended-header flag): the longest known signature the file starts with."""
    head = reader.data[: max(map(len, UBO2014_SIGNATURES))].tobytes().decode("latin-1")
    matches = [s for s in UBO2014_SIGNATURES if head.startswith(s)]
    if not matches:
        raise BtfInputError(f"'{reader.path}' is not a UBO2014 BTF: unknown signature {head[:10]!r}")
    signature = max(matches, key=len)
    reader.pos = len(signature)
    return (signature, *UBO2014_SIGNATURES[signature])


def _read_meta(reader: _Reader) -> dict:
    """The meta-data block (``read_meta_data.m``); its first field is its own length."""
    start = reader.pos
    size, version = reader.scalar("<u4"), reader.scalar("<u4")
    meta = {
        "measurement_setup": reader.text(META_TEXT_BYTES),
        "image_sensor": reader.text(META_TEXT_BYTES),
        "light_source": reader.text(META_TEXT_BYTES),
        "ppmm": reader.scalar("<f4"),
        "rgb_scale_factor": reader.array("<f4", 3).tolist(),
        "cosine_flag": bool(reader.scalar("<u4")) if version > 1 else False,
    }
    if version > 2:
        reader.array("u1", reader.scalar("<u4"))  # the measurement's XML description
    meta["channel_names"] = ["R", "G", "B"]
    if version > 3:
        meta["channel_names"] = [reader.text(reader.scalar("<u4")) for _ in range(reader.scalar("<u4"))]
    if reader.pos != start + size or not meta["channel_names"]:
        raise BtfInputError(
            f"UBO2014 BTF '{reader.path}': meta data should be {size} bytes, read {reader.pos - start} (corrupt header)"
        )
    return meta


def _read_sampling(reader: _Reader) -> tuple[torch.Tensor, torch.Tensor]:
    """(lights, views) as (n, 2) theta, phi radians; every view lists the same lights."""
    views, lights = [], None
    for _ in range(reader.scalar("<u4")):
        views.append(reader.array("<f4", 2).astype(np.float64))
        count = reader.scalar("<u4")
        these = reader.matrix("<f4", count, 2).astype(np.float64)
        if lights is None:
            lights = these
        elif len(these) != len(lights):
            raise BtfInputError(f"UBO2014 BTF '{reader.path}': views with different light counts are not supported")
    if lights is None or not len(lights):
        raise BtfInputError(f"UBO2014 BTF '{reader.path}' lists no view or light direction")
    return torch.from_numpy(lights), torch.from_numpy(np.stack(views))


def _read_header(reader: _Reader) -> _Header:
    """The common header (``read_common_header.m``), or a legacy PVF's shorter one; leaves the
    reader at the variant's data."""
    signature, variant, extended = _signature(reader)
    if variant == "BDI":
        raise BtfInputError(f"UBO2014 BTF '{reader.path}': the uncompressed BDI variant is not supported")
    if variant == "PVF" and reader.scalar("<i4") == _PVF_LEGACY_MAGIC:
        reader.scalar("<u4")  # component count, given again per view slot
        width, height = reader.scalar("<u4"), reader.scalar("<u4")
        reader.scalar("<u4")  # view slots: one per view
        lights, views = _read_sampling(reader)
        return _Header(variant, signature, extended, lights, views, width, height, legacy=True)
    reader.pos = len(signature)
    meta = _read_meta(reader)
    lights, views = _read_sampling(reader)
    width, height = reader.scalar("<u4"), reader.scalar("<u4")
    if signature.endswith("R"):
        meta["rotations"] = len(reader.matrix("<f4", reader.scalar("<u4"), 9))  # local frames, unused
    channels, cosine = len(meta["channel_names"]), meta.pop("cosine_flag")
    return _Header(variant, signature, extended, lights, views, width, height, channels, cosine, meta=meta)


def _factor_pair(reader: _Reader, dtype: str) -> tuple[np.ndarray, np.ndarray]:
    """(U, SxV) after their sizes and the singular values (already inside SxV, so skipped)."""
    components, rows, cols = reader.scalar("<u4"), reader.scalar("<u4"), reader.scalar("<u4")
    reader.array(dtype, components)
    return reader.matrix(dtype, rows, components), reader.matrix(dtype, cols, components)


def _check_rows(reader: _Reader, matrix: np.ndarray, expected: tuple[int, ...], what: str) -> None:
    if matrix.shape[0] not in expected:
        raise BtfInputError(
            f"UBO2014 BTF '{reader.path}': {what} has {matrix.shape[0]} rows, expected one of {expected} "
            "(corrupt file?)"
        )


# ---- reconstruction: values (n, C, H * W) at (light, view) index pairs; pixel x + W * y


def _dfmf_factors(reader: _Reader, header: _Header) -> tuple[dict, list[tuple[np.ndarray, np.ndarray]]]:
    """A DFMF file's colour model, mean and matrix, then per decorrelated channel the SVD of
    its (light x view, pixel) matrix, stored either way round, as (angular (nL * nV, k),
    spatial (W * H, k)) views of the map: nothing of the factors is read until indexed."""
    reader.scalar("<u4")  # component count, given again per channel
    model = {
        "color_model": reader.scalar("<i4"),
        "color_mean": _float(reader.array("<f4", 3)),
        "color_matrix": _float(reader.matrix("<f4", 3, 3)),
    }
    n_lv, n_px = len(header.lights) * len(header.views), header.width * header.height
    pairs = []
    for _ in range(header.channels):
        u, sxv = _factor_pair(reader, reader.scalar_type())
        _check_rows(reader, u, (n_lv, n_px), "a DFMF U")
        angular, spatial = (u, sxv) if u.shape[0] == n_lv else (sxv, u)
        _check_rows(reader, spatial, (n_px,), "a DFMF spatial factor")
        pairs.append((angular, spatial))
    return model, pairs


def _dfmf_values(reader: _Reader, header: _Header, lv: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """Values at the angular rows lv (light + nL * view), and the colour model."""
    model, pairs = _dfmf_factors(reader, header)
    return torch.stack([_float(angular)[lv] @ _float(spatial).T for angular, spatial in pairs], dim=1), model


def _fmf_drr(reader: _Reader, header: _Header) -> int:
    """The FMF extension (version byte; dynamic-range method; height map, skipped): the method."""
    if not header.extended:
        return 0
    version = reader.scalar("u1")
    if version >= 3:
        raise BtfInputError(f"UBO2014 BTF '{reader.path}': unknown FMF header version {version}")
    method = reader.scalar("<u4") if version >= 1 else 0
    if version >= 2:
        reader.matrix("<f2", reader.scalar("<u4"), reader.scalar("<u4"))
    return method


def _fmf_values(reader: _Reader, header: _Header, lv: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """One SVD of the (channel x light x view, pixel) matrix, or of (channel x pixel, light x view)."""
    method = _fmf_drr(reader, header)
    reader.scalar("<u4")  # component count to load, given again below
    u, sxv = _factor_pair(reader, reader.scalar_type())
    c, n_lv, n_px = header.channels, len(header.lights) * len(header.views), header.width * header.height
    _check_rows(reader, u, (c * n_lv, c * n_px), "the FMF U")
    if u.shape[0] == c * n_lv:
        _check_rows(reader, sxv, (n_px,), "the FMF SxV")
        values = torch.einsum("nck,pk->ncp", _float(u).reshape(n_lv, c, -1)[lv], _float(sxv))
    else:
        _check_rows(reader, sxv, (n_lv,), "the FMF SxV")
        values = torch.einsum("pck,nk->ncp", _float(u).reshape(n_px, c, -1), _float(sxv)[lv])
    return values, {"dynamic_range_reduction": method}


def _pvf_slot(reader: _Reader) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One view slot's PCA as views of the map: (mean, components, weights)."""
    dtype = reader.scalar_type()
    components, weights, dimension = reader.scalar("<u4"), reader.scalar("<u4"), reader.scalar("<u4")
    reader.array(dtype, components)  # eigenvalues
    mean = reader.array(dtype, dimension)
    return mean, reader.matrix(dtype, dimension, components), reader.matrix(dtype, weights, components)


def _pvf_decode(reader: _Reader, header: _Header, slot: tuple, lights: torch.Tensor) -> torch.Tensor:
    """One view at the chosen lights, (n, C, H * W): PCA of its (channel x light, pixel)
    matrix, or of (channel x pixel, light)."""
    mean, basis, weight = (_float(a) for a in slot)
    c, n_l, n_px = header.channels, len(header.lights), header.width * header.height
    _check_rows(reader, basis, (c * n_l, c * n_px), "a PVF component matrix")
    if basis.shape[0] == c * n_l:
        _check_rows(reader, weight, (n_px,), "a PVF weight matrix")
        light_fields = torch.einsum("lck,pk->lcp", basis.reshape(n_l, c, -1)[lights], weight)
        return light_fields + mean.reshape(n_l, c)[lights, :, None]
    _check_rows(reader, weight, (n_l,), "a PVF weight matrix")
    return torch.einsum("pck,lk->lcp", basis.reshape(n_px, c, -1), weight[lights]) + mean.reshape(n_px, c).T


def _pvf_values(reader: _Reader, header: _Header, lights: torch.Tensor, views: torch.Tensor) -> torch.Tensor:
    """Per view slot one PCA; only the views asked for are decoded."""
    slots = len(header.views)
    if not header.legacy:
        reader.scalar("<u4")  # component count, given again per slot
        slots = reader.scalar("<u4")
    if slots != len(header.views):
        raise BtfInputError(f"UBO2014 BTF '{reader.path}': {slots} PVF view slots for {len(header.views)} views")
    factors = [_pvf_slot(reader) for _ in range(slots)]
    return torch.cat([_pvf_decode(reader, header, factors[v], lights) for v in views.tolist()])


def _undecorrelate(values: torch.Tensor, model: dict, where: Path) -> torch.Tensor:
    """RGB from btflib's colour models (``undecorrelate.m``) over the channel axis of (n, C, P)."""
    code = model.get("color_model", COLOR_MODEL_RGB)
    if code == COLOR_MODEL_RGB:
        return values
    if values.shape[1] != 3:
        raise BtfInputError(f"UBO2014 BTF '{where}': colour model {code} needs 3 channels, has {values.shape[1]}")
    if code == _COLOR_MODEL_YUV:
        return torch.einsum("rc,ncp->nrp", _YUV_TO_RGB, values)
    if code == COLOR_MODEL_PCA:
        return torch.einsum("ncp,cr->nrp", values, model["color_matrix"]) + model["color_mean"][None, :, None]
    if code == _COLOR_MODEL_YCOCG:
        return torch.einsum("rc,ncp->nrp", _YCOCG_TO_RGB, values)
    if code == _COLOR_MODEL_LOG_RGB:
        return torch.exp(values) - DRR_EPS
    if code not in (_COLOR_MODEL_LOG_Y, _COLOR_MODEL_LOG_YUV, _COLOR_MODEL_LOG_Y_RATIOS):
        raise BtfInputError(f"UBO2014 BTF '{where}': colour model {code} (Lab or spectral) is not supported")
    y, u, v = values.unbind(1)
    y = torch.exp(y) - DRR_EPS
    if code == _COLOR_MODEL_LOG_YUV:
        u, v = (torch.sign(t) * torch.exp(t.abs() + math.log(DRR_EPS)) for t in (u, v))
    if code == _COLOR_MODEL_LOG_Y_RATIOS:
        u, v = u * (y + DRR_EPS), v * (y + DRR_EPS)
    return torch.einsum("rc,ncp->nrp", _YUV_TO_RGB, torch.stack((y, u, v), dim=1))


def _selection(indices: Sequence[int] | None, count: int, what: str, where: Path) -> torch.Tensor:
    if indices is None:
        return torch.arange(count)
    chosen = torch.as_tensor(list(indices), dtype=torch.long)
    if len(chosen) and (chosen.min() < 0 or chosen.max() >= count):
        raise BtfInputError(f"UBO2014 BTF '{where}' has {count} {what} directions: index out of range in {indices}")
    return chosen


def _open(path: Path) -> _Reader:
    if not path.is_file():
        raise BtfInputError(f"UBO2014 BTF '{path}' does not exist")
    return _Reader(path)


def read_ubo2014_header(path: str | os.PathLike) -> dict:
    """The sampling of a UBO2014 file without its data, to choose indices for
    :func:`read_ubo2014_btf`: ``lights`` and ``views`` (n, 2) theta, phi in degrees, and the
    variant, width, height and channels."""
    header = _read_header(_open(Path(path)))
    return {
        "variant": header.variant,
        "lights": torch.rad2deg(header.lights),
        "views": torch.rad2deg(header.views),
        "width": header.width,
        "height": header.height,
        "channels": header.channels,
    }


def _check_end(reader: _Reader) -> None:
    if reader.pos != reader.size:
        raise BtfInputError(
            f"UBO2014 BTF '{reader.path}': {reader.size - reader.pos} bytes after the data (corrupt file?)"
        )


def _finish(
    values: torch.Tensor, model: dict, header: _Header, grid_l: torch.Tensor, grid_v: torch.Tensor, where: Path
) -> torch.Tensor:
    """Stored values (n, C, P) at light and view indices grid_l, grid_v to the radiometry of
    CONVENTIONS (colour model, dynamic-range reduction, cosine), refusing what no image holds:
    one place, so the full decode and the random access of a file cannot disagree."""
    values = _undecorrelate(values, model, where)
    if model.get("dynamic_range_reduction"):
        values = torch.exp(values) - DRR_EPS
    if not header.cosine_flag:
        values = values * torch.cos(header.lights[grid_l, 0]).float()[:, None, None]
    bad = ~torch.isfinite(values).flatten(1).all(1) | (values.abs().flatten(1).amax(1) > PIXEL_MAX)
    if bad.any():
        i = int(bad.int().argmax())
        raise BtfInputError(
            f"UBO2014 BTF '{where}': light {int(grid_l[i])}, view {int(grid_v[i])} decodes to "
            "NaN, infinite or out-of-range values (corrupt file?)"
        )
    return values


def read_ubo2014_btf(
    path: str | os.PathLike, *, lights: Sequence[int] | None = None, views: Sequence[int] | None = None
) -> SampleSet:
    """Reconstruct the images of a Bonn UBO2014 ``.btf`` file (DFMF, FMF or PVF variant).

    ``lights`` and ``views`` pick indices into the file's light and view directions (see
    :func:`read_ubo2014_header`); all by default, which for a 151 x 151, 400 x 400 BTF is
    43 GiB of float32. Images come view by view, lights fastest. Values are decoded as btflib
    does (colour model, dynamic-range reduction) and then follow the radiometry of
    CONVENTIONS: where the file's cosine flag says the cos(theta_l) factor is not in the data,
    it is multiplied in; the scale is the file's (its rgb_scale_factor is kept in meta, not
    applied). Factor row x + width * y is image row y (from the top), column x, as btflib and
    pysmtb lay it out; the Bonn angles are taken in the frame of CONVENTIONS. The uncompressed
    BDI variant is refused.
    """
    path = Path(path)
    reader = _open(path)
    header = _read_header(reader)
    n_l = len(header.lights)
    pick_l = _selection(lights, n_l, "light", path)
    pick_v = _selection(views, len(header.views), "view", path)
    grid_v, grid_l = (g.flatten() for g in torch.meshgrid(pick_v, pick_l, indexing="ij"))
    model: dict = {}
    if header.variant == "DFMF":
        values, model = _dfmf_values(reader, header, grid_l + n_l * grid_v)
    elif header.variant == "FMF":
        values, model = _fmf_values(reader, header, grid_l + n_l * grid_v)
    else:
        values = _pvf_values(reader, header, pick_l, pick_v)
    _check_end(reader)
    values = _finish(values, model, header, grid_l, grid_v, path)
    theta_l = header.lights[grid_l, 0]
    phi_l, phi_v = (torch.remainder(p, 2 * math.pi) for p in (header.lights[grid_l, 1], header.views[grid_v, 1]))
    return SampleSet(
        images=values.reshape(len(grid_l), header.channels, header.height, header.width),
        configs=torch.stack((theta_l, phi_l, header.views[grid_v, 0], phi_v), dim=1),
        meta={
            "format": "ubo2014",
            "variant": header.variant,
            "signature": header.signature,
            "cosine_flag": header.cosine_flag,
            **header.meta,
        },
    )


# ---- random access: from the map, only the factor rows that one image or texel needs


def _open_dfmf(path: Path) -> tuple[_Header, dict, list[tuple[np.ndarray, np.ndarray]]]:
    """Header, colour model and per channel factors (:func:`_dfmf_factors`) of a DFMF file."""
    reader = _open(path)
    header = _read_header(reader)
    if header.variant != "DFMF":
        raise BtfInputError(f"UBO2014 BTF '{path}' is {header.variant}: random access reads DFMF files only")
    model, pairs = _dfmf_factors(reader, header)
    _check_end(reader)
    return header, model, pairs


def _index(value: int, count: int, what: str, where: Path) -> int:
    if not 0 <= value < count:
        raise BtfInputError(f"UBO2014 BTF '{where}' has {count} {what}: index {value} is out of range")
    return int(value)


def read_ubo2014_image(path: str | os.PathLike, light: int, view: int) -> torch.Tensor:
    """The image (C, H, W) of light and view indices (as :func:`read_ubo2014_btf` numbers
    them) of a DFMF file, equal to that decode's image: one row of each channel's angular
    factor against its spatial factor, read from the memory-mapped file."""
    path = Path(path)
    header, model, pairs = _open_dfmf(path)
    n_l = len(header.lights)
    lv = _index(light, n_l, "light directions", path) + n_l * _index(view, len(header.views), "view directions", path)
    values = torch.stack([_float(spatial) @ _float(angular[lv]) for angular, spatial in pairs])[None]
    values = _finish(values, model, header, torch.tensor([light]), torch.tensor([view]), path)
    return values.reshape(header.channels, header.height, header.width)


def read_ubo2014_texel(path: str | os.PathLike, row: int, col: int) -> torch.Tensor:
    """Every configuration's value (nV, nL, C) of the texel at image row (from the top) and
    column of a DFMF file: one row of each channel's spatial factor against its angular factor,
    read from the memory-mapped file."""
    path = Path(path)
    header, model, pairs = _open_dfmf(path)
    pixel = _index(col, header.width, "columns", path) + header.width * _index(row, header.height, "rows", path)
    values = torch.stack([_float(angular) @ _float(spatial[pixel]) for angular, spatial in pairs], dim=1)
    n_l, n_v = len(header.lights), len(header.views)
    lv = torch.arange(n_l * n_v)
    values = _finish(values[..., None], model, header, lv % n_l, lv // n_l, path)
    return values.reshape(n_v, n_l, header.channels)
