"""Heights from normals on a masked, non-periodic domain (a free boundary).

A captured object (DiLiGenT, an RTI item) is neither periodic nor whole: pixels outside its
mask are not data, and the height has no boundary condition at the mask's edge or at the
image border. :func:`integrate_normals_masked` fits the height's forward differences to the
normals' slopes on the edges whose both ends are valid, in least squares,

    E(z) = sum_(edges r,c -> r,c+1) (z[r,c+1] - z[r,c] - (p[r,c] + p[r,c+1]) / 2)^2
         + sum_(edges r,c -> r+1,c) (z[r+1,c] - z[r,c] - (q[r,c] + q[r+1,c]) / 2)^2,

p = dz/dcolumn = -n_x / n_z and q = dz/drow = n_y / n_z (y is up, rows go down), by
conjugate gradients on the normal equations (the graph Laplacian of the valid pixels, which
is the natural, Neumann, condition at every edge of the domain), preconditioned by the exact
solve on the whole rectangle with a Neumann border (an FFT of the image's mirrored
extension), which leaves only the mask's shape to the iterations: a few tens of them. The
valid pixels have zero mean height (the constant is unknown; separate parts of the mask get
offsets the normals cannot tell); pixels outside are 0.
Frankot-Chellappa (:func:`integrate_normals`) instead assumes a periodic, whole image: right
for a rectified tile, but on a masked object its wrap-around and the zeros outside bend the
surface.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .errors import BtfInputError

#: The slope of a normal is capped where n_z falls below this (a silhouette's grazing
#: normals would give unbounded slopes).
MIN_NZ = 1e-3


def _forward(z: torch.Tensor, edge_x: torch.Tensor, edge_y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return (z[:, 1:] - z[:, :-1]) * edge_x, (z[1:] - z[:-1]) * edge_y


def _adjoint(ex: torch.Tensor, ey: torch.Tensor) -> torch.Tensor:
    """The adjoint of _forward: a (column-, row-) difference field back onto the pixels."""
    return F.pad(ex, (1, 0)) - F.pad(ex, (0, 1)) + F.pad(ey, (0, 0, 1, 0)) - F.pad(ey, (0, 0, 0, 1))


def integrate_normals_masked(
    normals: torch.Tensor, mask: torch.Tensor | None = None, *, tolerance: float = 1e-6, max_iterations: int = 500
) -> torch.Tensor:
    """The height (H, W) texels whose slopes best fit unit normals (3, H, W) on the valid
    pixels of `mask` (H, W) bool (None: all), free at every edge of the domain (see the
    module docstring). tolerance: relative residual of the normal equations at which the
    preconditioned conjugate gradients stop, after at most max_iterations.

    >>> n = torch.stack((torch.full((6, 7), -0.3), torch.full((6, 7), -0.2), torch.ones(6, 7)))
    >>> z = integrate_normals_masked(n / n.norm(dim=0))
    >>> round(float(z[0, 1] - z[0, 0]), 6), round(float(z[1, 0] - z[0, 0]), 6)
    (0.3, -0.2)
    """
    if normals.ndim != 3 or normals.shape[0] != 3:
        raise BtfInputError(f"normals must be (3, H, W), got {tuple(normals.shape)}")
    h, w = normals.shape[1:]
    valid = torch.ones(h, w, dtype=torch.bool, device=normals.device) if mask is None else mask.to(torch.bool)
    if valid.shape != (h, w):
        raise BtfInputError(f"mask must be ({h}, {w}) to match the normals, got {tuple(valid.shape)}")
    if not valid.any():
        return torch.zeros(h, w, device=normals.device)
    n = normals.double()
    nz = n[2].clamp_min(MIN_NZ)
    p = torch.where(valid, -n[0] / nz, 0.0)
    q = torch.where(valid, n[1] / nz, 0.0)
    inside = valid.double()
    edge_x = (valid[:, 1:] & valid[:, :-1]).double()
    edge_y = (valid[1:] & valid[:-1]).double()
    target = _adjoint(0.5 * (p[:, 1:] + p[:, :-1]) * edge_x, 0.5 * (q[1:] + q[:-1]) * edge_y)
    inverse = _neumann_inverse(h, w, normals.device)

    def precondition(r: torch.Tensor) -> torch.Tensor:
        return inside * _neumann_solve(inside * r, inverse)

    z = torch.zeros(h, w, dtype=torch.float64, device=normals.device)
    residual = target.clone()
    pre = precondition(residual)
    direction = pre.clone()
    rho = float((residual * pre).sum())
    stop = tolerance**2 * max(float((target * target).sum()), 1e-300)
    for _ in range(max_iterations):
        if float((residual * residual).sum()) <= stop:
            break
        ad = _adjoint(*_forward(direction, edge_x, edge_y))
        step = rho / float((direction * ad).sum())
        z += step * direction
        residual -= step * ad
        pre = precondition(residual)
        rho, rho_old = float((residual * pre).sum()), rho
        direction = pre + (rho / rho_old) * direction
    z = z - z[valid].mean()
    return torch.where(valid, z, 0.0).to(torch.float32)


def _neumann_inverse(h: int, w: int, device: torch.device) -> torch.Tensor:
    """1 / the eigenvalues of the rectangle's Neumann graph Laplacian, on the FFT grid of its
    mirrored (2h, 2w) extension (0 for the constant, which it cannot solve for)."""
    ky = 2 - 2 * torch.cos(torch.pi * torch.arange(2 * h, dtype=torch.float64, device=device) / h)
    kx = 2 - 2 * torch.cos(torch.pi * torch.arange(2 * w, dtype=torch.float64, device=device) / w)
    eigen = ky[:, None] + kx[None, :]
    eigen[0, 0] = 1.0
    inverse = 1 / eigen
    inverse[0, 0] = 0.0
    return inverse


def _neumann_solve(r: torch.Tensor, inverse: torch.Tensor) -> torch.Tensor:
    """Solve the rectangle's Neumann Laplacian for r (H, W) (zero mean): the periodic solve of
    the mirrored extension, whose edges repeat, so the wrap is the Neumann condition."""
    h, w = r.shape
    mirrored = torch.cat((r, r.flip(0)), 0)
    mirrored = torch.cat((mirrored, mirrored.flip(1)), 1)
    return torch.fft.ifft2(torch.fft.fft2(mirrored) * inverse).real[:h, :w]


def integrate_normals(normals: torch.Tensor) -> torch.Tensor:
    """Frankot-Chellappa: the periodic zero-mean height (H, W) whose gradient best fits normals (3, H, W).

    The fit uses the central-difference operator of the renderer, so that
    normals_from_height(integrate_normals(n)) reproduces integrable normals.
    """
    nz = normals[2].clamp_min(MIN_NZ)
    p = -normals[0] / nz  # dh/dx
    q = normals[1] / nz  # dh/drow = -dh/dy
    h, w = p.shape
    ku = torch.fft.fftfreq(w, dtype=torch.float64, device=p.device)[None, :] * 2 * math.pi
    kv = torch.fft.fftfreq(h, dtype=torch.float64, device=p.device)[:, None] * 2 * math.pi
    du = 1j * torch.sin(ku)  # central difference along columns, in Fourier space
    dv = 1j * torch.sin(kv)
    den = du.abs() ** 2 + dv.abs() ** 2
    num = du.conj() * torch.fft.fft2(p.double()) + dv.conj() * torch.fft.fft2(q.double())
    z = torch.where(den > 1e-12, num / torch.where(den > 1e-12, den, torch.ones_like(den)), 0)
    return torch.fft.ifft2(z).real.float()
