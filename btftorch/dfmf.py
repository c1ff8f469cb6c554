"""A BTF written as a Bonn UBO2014 DFMF ``.btf`` file, and what that costs.

:func:`write_ubo2014_dfmf` streams the views of a BTF into the file, :func:`btf_to_dfmf`
writes a BTF folder so, and :func:`dfmf_error` measures a file against its folder (PSNR and
size). :mod:`btftorch.ubo2014` reads the file back, whole or one image or texel at a time.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .errors import BtfInputError
from .io import EXR_EXTS, atomic_write, read_exr
from .samplesets import MANIFEST_NAME, direction_key, manifest_entries
from .ubo2014 import COLOR_MODEL_PCA, COLOR_MODEL_RGB, META_TEXT_BYTES, read_ubo2014_btf, read_ubo2014_header

DFMF_SIGNATURE = b"!DFMF08FCR"
DFMF_DTYPES = {"float16": "<f2", "float32": "<f4", "float64": "<f8"}
#: The meta-data layout written: version 4 is the first to name the channels.
_META_VERSION = 4
#: Three channels are written decorrelated: principal colour axes, strongest first.
_CHANNEL_NAMES = {1: ("Y",), 3: ("PC1", "PC2", "PC3")}


def _u32(*values: int) -> bytes:
    return np.asarray(values, "<u4").tobytes()


def _text(value: str) -> bytes:
    """A NUL-terminated, NUL-padded text field of the meta-data block."""
    return value.encode("latin-1")[: META_TEXT_BYTES - 1].ljust(META_TEXT_BYTES, b"\0")


def _dfmf_meta(channels: int) -> bytes:
    """The meta-data block (``read_meta_data.m``, version 4): cosine flag 1, because our images
    are radiance with cos(theta_l) in them (CONVENTIONS), so a reader must not multiply it in."""
    names = _CHANNEL_NAMES.get(channels, tuple(f"C{i}" for i in range(channels)))
    body = _u32(_META_VERSION) + _text("btftorch") + _text("synthetic") + _text("directional, unit strength")
    body += np.asarray([0.0, 1.0, 1.0, 1.0], "<f4").tobytes()  # ppmm unknown; rgb_scale_factor 1
    body += _u32(1) + _u32(0)  # cosine flag; an empty XML description
    body += _u32(channels) + b"".join(_u32(len(n)) + n.encode("latin-1") for n in names)
    return _u32(len(_u32(0)) + len(body)) + body  # the length counts its own field


def _dfmf_header(lights: torch.Tensor, views: torch.Tensor, height: int, width: int, channels: int) -> bytes:
    """The common header (``read_common_header.m``): every view lists all lights (theta, phi
    radians, float32); no local frames (a rotation count of 0)."""
    light_bytes = _u32(len(lights)) + lights.numpy().astype("<f4").tobytes()
    sampling = _u32(len(views)) + b"".join(v.numpy().astype("<f4").tobytes() + light_bytes for v in views)
    return DFMF_SIGNATURE + _dfmf_meta(channels) + sampling + _u32(width, height) + _u32(0)


def _dfmf_model_block(components: int, color_model: int, color_matrix: torch.Tensor) -> bytes:
    """The DFMF head: component count (the most of any channel; each channel gives its own),
    colour model, mean (zero) and matrix."""
    return (
        _u32(components)
        + np.asarray([color_model], "<i4").tobytes()
        + np.zeros(3, "<f4").tobytes()
        + color_matrix.numpy().astype("<f4").tobytes()
    )


def _decorrelation(view_rows: torch.Tensor) -> torch.Tensor:
    """The orthonormal colour matrix (3, 3) whose rows are the principal colour axes of one
    view's rows (3, L, P), strongest first (its uncentred second moment's eigenvectors).
    Orthonormal, so an error in the decorrelated channels is the same error in RGB; a
    material's luminance holds nearly all of its energy (99.9 % on the stones), so the
    components go where the energy is instead of a third to each of R, G and B."""
    _, vectors = torch.linalg.eigh(torch.einsum("clp,dlp->cd", view_rows, view_rows))
    return vectors.flip(1).mT.contiguous()


#: Pixels per block of the streaming SVD's V update.
_ROWS_PER_BLOCK = 8192


@dataclass
class _StreamingSvd:
    """A truncated SVD of the matrix of rows appended so far: U (n, k), S (k), V (P, k). A
    block of rows is folded in by Brand's update: its projection on V and an orthonormal
    basis of its residual (QR) make a small (k + L) square matrix whose SVD rotates the
    factors. It is exact while the rank stays within what is kept, so one pass over the
    views, a few views in memory, gives the factorisation."""

    u: torch.Tensor
    s: torch.Tensor
    v: torch.Tensor

    @classmethod
    def empty(cls, pixels: int) -> _StreamingSvd:
        zeros = torch.zeros
        return cls(
            zeros(0, 0, dtype=torch.float64), zeros(0, dtype=torch.float64), zeros(pixels, 0, dtype=torch.float64)
        )

    def append(self, rows: torch.Tensor, keep: int) -> None:
        """Fold in rows (L, P), then keep the ``keep`` strongest components."""
        k = len(self.s)
        projection = rows @ self.v
        q, r = torch.linalg.qr((rows - projection @ self.v.T).T)
        middle = torch.cat(
            (
                torch.cat((torch.diag(self.s), rows.new_zeros(k, q.shape[1])), dim=1),
                torch.cat((projection, r.T), dim=1),
            ),
            dim=0,
        )
        mu, ms, mvh = torch.linalg.svd(middle, full_matrices=False)
        mu, ms, mv = mu[:, :keep], ms[:keep], mvh.T[:, :keep]
        self.u = torch.cat((self.u @ mu[:k], mu[k:]), dim=0)
        self.s = ms
        # In blocks of pixels: the new V is the only (P, keep) array made beside the old.
        v = self.v.new_empty(self.v.shape[0], mv.shape[1])
        for start in range(0, len(v), _ROWS_PER_BLOCK):
            part = slice(start, start + _ROWS_PER_BLOCK)
            torch.addmm(q[part] @ mv[k:], self.v[part], mv[:k], out=v[part])
        self.v = v

    def truncate(self, keep: int) -> None:
        self.u, self.s, self.v = self.u[:, :keep], self.s[:keep], self.v[:, :keep]


def _shares(svds: list[_StreamingSvd], components: int) -> list[int]:
    """How many of ``components`` each channel keeps: the strongest singular values of all
    channels together (every component costs the same bytes, so this is the least squared
    error for the size)."""
    strength = torch.cat([svd.s for svd in svds])
    channel = torch.cat([torch.full((len(svd.s),), c) for c, svd in enumerate(svds)])
    kept = channel[strength.argsort(descending=True)[:components]]
    return [int((kept == c).sum()) for c in range(len(svds))]


def _factor_bytes(u: torch.Tensor, s: torch.Tensor, sxv: torch.Tensor, dtype: str, where: Path) -> bytes:
    """One channel's factor pair as the reader reads it: scalar size, sizes, S, U, SxV (row-major)."""
    arrays = [a.numpy().astype(dtype) for a in (s, u, sxv)]
    if not all(np.isfinite(a).all() for a in arrays):
        raise ValueError(
            f"{where}: the factors do not fit {np.dtype(dtype).name} (too large values): use dtype='float32'"
        )
    head = bytes([np.dtype(dtype).itemsize]) + _u32(len(s), len(u), len(sxv))
    return head + b"".join(a.tobytes() for a in arrays)


def _view_rows(images: torch.Tensor, shape: tuple[int, int, int, int], view: int, where: Path) -> torch.Tensor:
    """One view's images (L, C, H, W) as rows (C, L, H * W), pixel x + W * y as the layout has it."""
    if tuple(images.shape) != shape:
        raise ValueError(f"{where}: view {view} gave images of shape {tuple(images.shape)}, expected {shape}")
    if not torch.isfinite(images).all():
        raise ValueError(f"{where}: view {view} has NaN or infinite pixel values")
    return images.detach().to(torch.float64).flatten(2).transpose(0, 1)


def write_ubo2014_dfmf(
    path: str | os.PathLike,
    images_of_view: Callable[[int], torch.Tensor],
    lights: torch.Tensor,
    views: torch.Tensor,
    *,
    components: int,
    height: int,
    width: int,
    channels: int = 3,
    dtype: str = "float16",
) -> int:
    """Write a BTF as a Bonn UBO2014 DFMF file, which :func:`read_ubo2014_btf` (and btflib's
    ``read_ubo_dfmf.m``) reads; returns its size in bytes.

    lights (nL, 2) and views (nV, 2) are (theta, phi) radians. ``images_of_view(v)`` gives view
    v's images (nL, C, H, W), lights in the order of ``lights``; it is called once per view, in
    order, so no more than a few views are in memory beside the factors. The layout is the
    Bonn group's DFMF: three channels are decorrelated by the principal colour axes of the
    first view (colour model 3, an orthonormal matrix: the file's channels times it are RGB);
    then per channel the SVD of the (light + nL * view, x + W * y) matrix, computed in one pass
    over the views (:class:`_StreamingSvd`). ``components`` is the number kept in all, shared
    among the channels by their singular values (mostly the luminance). Each channel's U
    (orthonormal columns) and SxV (right singular vectors times the singular values) are
    stored as ``dtype`` (float16 as the Bonn files have it, float32 or float64). The cosine
    flag is set: the values are radiance, cos(theta_l) included. Written atomically.
    """
    path = Path(path)
    if dtype not in DFMF_DTYPES:
        raise ValueError(f"{path}: dtype must be one of {', '.join(DFMF_DTYPES)}, got {dtype!r}")
    lights, views = (torch.as_tensor(d, dtype=torch.float64).reshape(-1, 2) for d in (lights, views))
    if components < 1 or not len(lights) or not len(views):
        raise ValueError(f"{path}: needs at least one component, light and view")
    shape = (len(lights), channels, height, width)
    svds = [_StreamingSvd.empty(height * width) for _ in range(channels)]
    # Brand's update costs about P k (k + L) per fold of L rows: folding several views at once
    # (at least k / 2 rows) keeps the pass near P k^2 per view block instead of per view.
    block_views = max(1, math.ceil(components / 2 / len(lights)))
    matrix, pending = torch.eye(channels, dtype=torch.float64), []
    for v in range(len(views)):
        rows = _view_rows(images_of_view(v), shape, v, path)
        if v == 0 and channels == 3:
            matrix = _decorrelation(rows)
        # float32 while pending (the images' own precision), float64 one channel at a time
        pending.append(torch.einsum("dc,clp->dlp", matrix, rows).float())
        if len(pending) == block_views or v == len(views) - 1:
            block = torch.cat(pending, dim=1)
            shares = _shares(svds, components) if len(svds[0].s) else [components] * channels
            for svd, rows_c, share in zip(svds, block, shares):
                # Room beyond the current share for a channel whose later views gain weight.
                svd.append(rows_c.double(), min(components, share + max(16, share // 4)))
            pending = []
    shares = _shares(svds, components)
    for svd, share in zip(svds, shares):
        svd.truncate(share)
    color_model = COLOR_MODEL_PCA if channels == 3 else COLOR_MODEL_RGB
    head = _dfmf_header(lights, views, height, width, channels)
    head += _dfmf_model_block(max(shares), color_model, matrix if channels == 3 else torch.eye(3))
    with atomic_write(path) as tmp, open(tmp, "wb") as out:
        out.write(head)
        for svd in svds:
            out.write(_factor_bytes(svd.u, svd.s, svd.v * svd.s, DFMF_DTYPES[dtype], path))
    return path.stat().st_size


# ---- a BTF folder to a DFMF file, and what it costs


@dataclass
class _Grid:
    """A BTF folder's configurations as a light x view grid: files[v][l], directions in degrees."""

    folder: Path
    lights: list[tuple[float, float]]
    views: list[tuple[float, float]]
    files: list[list[str]]
    shape: tuple[int, int, int]  # (C, H, W) of the first image

    def images_of_view(self, v: int) -> torch.Tensor:
        """View v's images (nL, C, H, W), each the shape of the folder's first."""
        images = [read_exr(self.folder / name) for name in self.files[v]]
        for name, image in zip(self.files[v], images):
            if tuple(image.shape) != self.shape:
                raise BtfInputError(
                    f"{self.folder}: '{name}' is {tuple(image.shape)} (C, H, W), the first image {self.shape}"
                )
        return torch.stack(images)


def _btf_grid(folder: str | os.PathLike) -> _Grid:
    """The grid of a BTF folder btftorch wrote (manifest.json, linear EXRs), lights and views in
    the order they first appear; refused unless every light x view pair is there once (a DFMF
    file has no place for a missing image) and every light is white and of unit strength."""
    folder = Path(folder)
    if not (folder / MANIFEST_NAME).is_file():
        raise BtfInputError(f"BTF folder '{folder}' has no {MANIFEST_NAME}")
    entries, color_space, space, _ = manifest_entries(folder)
    if (
        color_space != "linear"
        or space != "rectified"
        or any(Path(e.file).suffix.lower() not in EXR_EXTS for e in entries)
    ):
        raise BtfInputError(f"{folder}: a DFMF file holds rectified linear images: the folder must list EXR files only")
    if any(e.light is not None and e.light != (1.0, 1.0, 1.0) for e in entries):
        raise BtfInputError(f"{folder}: a DFMF file has no place for per-image light intensities")
    lights: dict[tuple, int] = {}
    views: dict[tuple, int] = {}
    cells: dict[tuple[int, int], str] = {}
    for e in entries:
        tl, pl, tv, pv = e.degrees
        light = lights.setdefault(direction_key(tl, pl), len(lights))
        view = views.setdefault(direction_key(tv, pv), len(views))
        cells[(light, view)] = e.file
    if not entries or len(cells) != len(entries) or len(cells) != len(lights) * len(views):
        raise BtfInputError(
            f"{folder}: its {len(entries)} configurations are not a full light x view grid "
            f"({len(lights)} lights x {len(views)} views would be {len(lights) * len(views)} distinct images)"
        )
    files = [[cells[(li, vi)] for li in range(len(lights))] for vi in range(len(views))]
    by_file = {e.file: e.degrees for e in entries}
    light_deg = [by_file[files[0][li]][:2] for li in range(len(lights))]
    view_deg = [by_file[files[vi][0]][2:] for vi in range(len(views))]
    return _Grid(folder, light_deg, view_deg, files, tuple(read_exr(folder / files[0][0]).shape))


def btf_to_dfmf(
    btf_folder: str | os.PathLike, path: str | os.PathLike, *, components: int, dtype: str = "float16"
) -> int:
    """Write a BTF folder (manifest.json, configurations on a full light x view grid) as a DFMF
    file (:func:`write_ubo2014_dfmf`: ``components`` in all, shared among the decorrelated
    channels), reading its EXRs one view at a time; returns the file's size in bytes. Lights
    and views are numbered in the order the manifest first lists them."""
    grid = _btf_grid(btf_folder)
    channels, height, width = grid.shape
    return write_ubo2014_dfmf(
        path,
        grid.images_of_view,
        torch.deg2rad(torch.tensor(grid.lights, dtype=torch.float64)),
        torch.deg2rad(torch.tensor(grid.views, dtype=torch.float64)),
        components=components,
        height=height,
        width=width,
        channels=channels,
        dtype=dtype,
    )


#: How far (degrees) a direction of a file may be from the folder's: the file holds float32 radians.
_MATCH_DEG = 1e-3


def _unit(degrees: torch.Tensor) -> torch.Tensor:
    theta, phi = torch.deg2rad(degrees.double()).unbind(1)
    return torch.stack((theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()), dim=1)


def _match(folder_dirs: list[tuple[float, float]], file_dirs: torch.Tensor, what: str, where: Path) -> list[int]:
    """The file's index of each of the folder's directions (degrees): the nearest, within _MATCH_DEG."""
    wanted = torch.tensor(folder_dirs, dtype=torch.float64)
    cosine, index = (_unit(wanted) @ _unit(file_dirs).T).max(dim=1)
    far = cosine < math.cos(math.radians(_MATCH_DEG))
    if far.any():
        direction = tuple(wanted[int(far.int().argmax())].tolist())
        raise BtfInputError(f"UBO2014 BTF '{where}' has no {what} direction {direction} (degrees) of the folder")
    return index.tolist()


def dfmf_error(btf_folder: str | os.PathLike, path: str | os.PathLike) -> dict:
    """How well a DFMF file holds a BTF folder: ``psnr_db`` over every image (peak 1, a white
    Lambertian texel facing the light, as :func:`btftorch.metrics.psnr`), and ``size_ratio``,
    the file's bytes over the bytes of every file in the folder. One view at a time of both."""
    path = Path(path)
    grid = _btf_grid(btf_folder)
    header = read_ubo2014_header(path)
    lights = _match(grid.lights, header["lights"], "light", path)
    views = _match(grid.views, header["views"], "view", path)
    squared, count = 0.0, 0
    for v, file_view in enumerate(views):
        reference = grid.images_of_view(v).double()
        decoded = read_ubo2014_btf(path, lights=lights, views=[file_view]).images.double()
        if decoded.shape != reference.shape:
            raise BtfInputError(
                f"'{path}' holds images of {tuple(decoded.shape[1:])}, the folder {tuple(reference.shape[1:])}"
            )
        squared += float(((decoded - reference) ** 2).sum())
        count += reference.numel()
    folder_bytes = sum(p.stat().st_size for p in grid.folder.rglob("*") if p.is_file())
    mse = squared / count
    return {
        "psnr_db": math.inf if mse == 0 else -10 * math.log10(mse),
        "size_ratio": path.stat().st_size / folder_bytes,
    }
