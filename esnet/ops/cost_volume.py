"""Correlation cost volumes: the one-sided ``correlation`` (DispNetC) and the two-sided ``local_correlation``
(ESNet's FMM), their fast paths (banded matmuls with hand-written backwards, for NCHW and for channels_last maps,
and per-channel plane products for images) and their traceable export path.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

from esnet.ops._common import check_count, is_nhwc
from esnet.ops._mode import exporting


def _check_feature_pair(left: Tensor, right: Tensor, name: str) -> None:
    if left.dim() != 4 or right.dim() != 4:
        raise ValueError(
            f"{name}: expected left and right of shape (B, C, H, W), got {tuple(left.shape)} and {tuple(right.shape)}"
        )
    if left.shape != right.shape:
        raise ValueError(
            f"{name}: left and right must have the same shape, got {tuple(left.shape)} and {tuple(right.shape)}"
        )
    if not left.is_floating_point() or left.dtype != right.dtype:
        raise ValueError(f"{name}: expected two floating tensors of one dtype, got {left.dtype} and {right.dtype}")


# ----------------------------------------------------------------------------------------------------------------
# One-sided correlation
# ----------------------------------------------------------------------------------------------------------------


def correlation_loop(left: Tensor, right: Tensor, max_disp: int = 40) -> Tensor:
    """Reference one-sided correlation, one tensor op per displacement (slow; used by tests and benchmarks).

    Args:
        left, right: ``(B, C, H, W)`` feature maps.
        max_disp: number of displacements ``D``; ``d = 0 .. D - 1`` pixels.

    Returns:
        ``(B, D, H, W)``: ``out[:, d, y, x] = mean_c left[:, c, y, x] * right[:, c, y, x - d]``, 0 where ``x - d < 0``.
    """
    _check_feature_pair(left, right, "correlation_loop")
    check_count(max_disp, "max_disp", minimum=1)
    B, _, H, W = left.shape
    out = left.new_zeros(B, max_disp, H, W)
    for d in range(min(max_disp, W)):
        out[:, d, :, d:] = (left[..., d:] * right[..., : W - d]).mean(1)
    return out


def correlation(left: Tensor, right: Tensor, max_disp: int = 40) -> Tensor:
    """One-sided 1-D cost volume of DispNetC / FADNet / ES-Net (vectorised, differentiable once).

    Args:
        left, right: ``(B, C, H, W)`` float feature maps of one shape and dtype.
        max_disp: number of displacements ``D``; ``d = 0 .. D - 1`` pixels.

    Returns:
        ``(B, D, H, W)``: ``out[:, d, y, x] = mean_c left[:, c, y, x] * right[:, c, y, x - d]``, 0 where ``x - d < 0``.
        Equal to ``correlation_loop`` up to float rounding, gradients included. Double backward is not supported.

    Each image row is cut into blocks of ``Wb`` pixels; one batched matmul multiplies every left block ``(Wb, C)``
    with the right window that it can match, ``(C, Wb + D - 1)``, and the ``D`` useful diagonals are read out of the
    products as a strided view. That keeps the work near ``2 B D C H W`` FLOPs at matmul speed, with no
    ``(B, C, D, H, W)`` intermediate.
    """
    _check_feature_pair(left, right, "correlation")
    check_count(max_disp, "max_disp", minimum=1)
    if exporting():
        return _shifted_correlation(left, right, 0, max_disp - 1)
    W = left.shape[-1]
    # Displacements of W or more never reach inside the image: their channels are all zero.
    d_eff = min(max_disp, W)
    out = _band_correlation(left, right, d_eff)
    if d_eff < max_disp:
        out = F.pad(out, (0, 0, 0, 0, 0, max_disp - d_eff))
    return out


def _shifted_correlation(left: Tensor, right: Tensor, lo: int, hi: int) -> Tensor:
    """Export path of ``correlation`` / ``local_correlation``: channel ``d - lo`` for ``d = lo .. hi`` is
    ``mean_c left(x) * right(x - d)``, with ``right`` zero-extended so that partners outside the row read 0."""
    W = left.shape[-1]
    pad_l, pad_r = max(hi, 0), max(-lo, 0)
    rp = F.pad(right, (pad_l, pad_r))
    # right(x - d) = rp(x - d + pad_l): columns pad_l - d .. pad_l - d + W - 1 of the padded map.
    planes = [(left * rp[..., pad_l - d : pad_l - d + W]).mean(1, keepdim=True) for d in range(lo, hi + 1)]
    return torch.cat(planes, 1)


def _band_correlation(left: Tensor, right: Tensor, D: int, Wb: int | None = None) -> Tensor:
    """Dispatch on memory layout: channels_last maps (the models' layout) stay NHWC, anything else goes NCHW.

    Converting between the two is a full transpose of both maps, which costs more than the correlation itself.
    ``Wb`` (row block width) defaults to the layout's best.
    """
    W = left.shape[-1]
    if is_nhwc(left) or is_nhwc(right):
        return _flat_correlation(left, right, 0, D - 1, Wb or _flat_block_width(W))
    return _BandCorrelation.apply(left.contiguous(), right.contiguous(), D, Wb or _block_width(W, D))


# ----------------------------------------------------------------------------------------------------------------
# Banded correlation of NCHW maps
# ----------------------------------------------------------------------------------------------------------------


def _block_width(W: int, D: int) -> int:
    """Row block width for ``_BandCorrelation``.

    Work per row is about ``W * (Wb + D - 1)`` multiply-adds per channel: narrow blocks waste less on the halo of
    ``D - 1`` columns, but matmuls narrower than about 16 columns run far below peak (widths measured:
    docs/benchmarks.md, ops). Prefer the least right padding of the row (a copy), then a width near 24.
    """
    if W <= 32:
        return W
    return min(range(16, 49), key=lambda wb: (-(-W // wb) * wb, abs(wb - 24), wb))


class _Geometry:
    """Sizes of the row-blocked layout: ``nb`` blocks of ``Wb`` per row (row padded to ``Wp``), ``n = H * nb``
    blocks per batch item, right windows of ``K = Wb + P`` columns, ``P = D - 1``; the first ``q`` windows of a map
    reach before its first pixel."""

    def __init__(self, B: int, C: int, H: int, W: int, D: int, Wb: int) -> None:
        self.B, self.C, self.H, self.W, self.D, self.Wb = B, C, H, W, D, Wb
        self.nb = -(-W // Wb)
        self.Wp = self.nb * Wb
        self.HWp = H * self.Wp
        self.n = H * self.nb
        self.P = D - 1
        self.K = Wb + self.P
        self.q = -(-self.P // Wb)


class _RightWindows:
    """The ``(n, C, K)`` right windows of each batch item, as strided views (no copy of the right map).

    Per channel the map is read flat, ``(H * Wp)``, so the window of block ``n`` (row ``h``, block ``k``) starts at
    flat index ``n * Wb - P`` for every ``n``: one uniform stride, hence one strided ``bmm`` per batch item. Windows
    at a row start read the previous row's (or channel's) tail; those products are exactly the ``x - d < 0``
    entries, masked to zero later. Only the first ``q`` windows would start before the map's storage: they come
    from a small zero-led copy of the map's first ``q`` blocks. A row that needs right padding gets one padded,
    zero-led copy of the whole map instead.
    """

    def __init__(self, g: _Geometry, src: Tensor, head: Tensor | None) -> None:
        self.g, self.src, self.head = g, src, head

    @classmethod
    def build(cls, right: Tensor, g: _Geometry) -> _RightWindows:
        B, C, H, W = right.shape
        if g.Wp == W:
            head = right.new_zeros(B, C, g.P + g.q * g.Wb)
            head[..., g.P :] = right.view(B, C, g.HWp)[..., : g.q * g.Wb]
            return cls(g, right, head)
        src = right.new_empty(B, C * g.HWp + g.P)
        src[:, : g.P] = 0
        img = src[:, g.P :].view(B, C, H, g.Wp)
        img[..., :W] = right
        img[..., W:] = 0
        return cls(g, src, None)

    def parts(self, b: int) -> list[tuple[int, int, Tensor]]:
        """``(first block, end block, windows)`` pieces covering blocks ``0 .. n - 1`` of batch item ``b``."""
        g, src = self.g, self.src[b]
        if self.head is None:
            return [(0, g.n, src.as_strided((g.n, g.C, g.K), (g.Wb, g.HWp, 1)))]
        head = self.head[b].as_strided((g.q, g.C, g.K), (g.Wb, g.P + g.q * g.Wb, 1))
        offset = src.storage_offset() + g.q * g.Wb - g.P
        main = src.as_strided((g.n - g.q, g.C, g.K), (g.Wb, g.HWp, 1), offset)
        return [(0, g.q, head), (g.q, g.n, main)]


class _BandCorrelation(torch.autograd.Function):
    """``correlation`` as banded matmuls with a hand-written backward (see ``correlation`` and ``_RightWindows``)."""

    @staticmethod
    def forward(ctx, left: Tensor, right: Tensor, D: int, Wb: int) -> Tensor:  # type: ignore[override]
        g = _Geometry(*left.shape, D, Wb)
        lp = F.pad(left, (0, g.Wp - g.W)) if g.Wp != g.W else left
        windows = _RightWindows.build(right, g)
        prod = left.new_empty(g.B, g.n, g.Wb, g.K)
        for b in range(g.B):
            blocks = _left_blocks(lp[b], g)
            for lo, hi, win in windows.parts(b):
                torch.bmm(blocks[lo:hi], win, out=prod[b, lo:hi])
        valid = _band_valid(g, left.device)
        out_rev = left.new_empty(g.B, D, g.H, g.nb, g.Wb)
        # Diagonal j = i + D-1-d of each (Wb, K) product is displacement d: stride K+1 along i, +1 along D-1-d.
        torch.where(valid, _band_view(prod, g), prod.new_zeros(()), out=out_rev.permute(0, 2, 3, 4, 1))
        out = out_rev.view(g.B, D, g.H, g.Wp)[..., : g.W].flip(1)
        out.mul_(1.0 / g.C)
        ctx.save_for_backward(lp, windows.src, windows.head)
        ctx.geometry = g
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        lp, src, head = ctx.saved_tensors
        g = ctx.geometry
        grad_left = grad_right = None
        if ctx.needs_input_grad[0]:
            windows = _RightWindows(g, src, head)
            gd = grad.flip(1).mul_(1.0 / g.C)
            if g.Wp != g.W:
                gd = F.pad(gd, (0, g.Wp - g.W))
            gd = gd.view(g.B, g.D, g.H, g.nb, g.Wb).permute(0, 2, 3, 4, 1)
            gprod = grad.new_zeros(g.B, g.n, g.Wb, g.K)
            _band_view(gprod, g).copy_(torch.where(_band_valid(g, grad.device), gd, gd.new_zeros(())))
            # (n, C, Wb) = windows (n, C, K) @ gprod^T (n, K, Wb). torch's batched matmul path wants a contiguous
            # result, so write blocks then move them to (C, n, Wb): a copy with Wb-long contiguous runs, cheap.
            gblk = grad.new_empty(g.B, g.n, g.C, g.Wb)
            for b in range(g.B):
                for lo, hi, win in windows.parts(b):
                    torch.bmm(win, gprod[b, lo:hi].transpose(1, 2), out=gblk[b, lo:hi])
            grad_left = gblk.transpose(1, 2).reshape(g.B, g.C, g.H, g.Wp)[..., : g.W]
        if ctx.needs_input_grad[1]:
            grad_right = _right_gradient(lp, grad, g)
        return grad_left, grad_right, None, None


def _left_blocks(lp_b: Tensor, g: _Geometry) -> Tensor:
    """``(n, Wb, C)`` view of one left map ``(C, H, Wp)``; row blocks are ``Wb`` apart in memory."""
    return lp_b.as_strided((g.n, g.Wb, g.C), (g.Wb, 1, g.HWp))


def _band_view(prod: Tensor, g: _Geometry) -> Tensor:
    """``(B, H, nb, Wb, D)`` view of the products ``(B, n, Wb, K)`` at ``j = i + e``; ``e = D-1-d``."""
    n, Wb, K = g.n, g.Wb, g.K
    return prod.as_strided((g.B, g.H, g.nb, Wb, g.D), (n * Wb * K, g.nb * Wb * K, Wb * K, K + 1, 1))


def _band_valid(g: _Geometry, device: torch.device) -> Tensor:
    """``(nb, Wb, D)`` bool: pixel ``x = k * Wb + i`` has a right partner at displacement ``d = D-1-e``."""
    x = torch.arange(g.Wp, device=device).view(g.nb, g.Wb, 1)
    e = torch.arange(g.D, device=device)
    return x >= (g.D - 1 - e)


def _right_gradient(lp: Tensor, grad: Tensor, g: _Geometry) -> Tensor:
    """``d loss / d right`` of ``correlation``: the same banded product seen from the right map.

    ``gr[c, j] = sum_d left[c, j + d] * grad[d, j + d] / C``. Per block of ``Wb`` right pixels that is
    ``(C, K) @ (K, Wb)``, with forward-looking left windows (flat layout, as in ``_RightWindows``) and a band that holds
    ``grad[d, j0 + jj + d]`` at ``(jj, jj + d)``; beyond the row's end it holds zeros. Computing it directly avoids
    summing overlapping window gradients.
    """
    B, C, H, W, Wb = g.B, g.C, g.H, g.W, g.Wb
    Wp, HWp, n, P, K, q = g.Wp, g.HWp, g.n, g.P, g.K, g.q
    # Windows read lp in place; only the last q windows run past the map's storage: they use a zero-tailed copy.
    tail = lp.new_zeros(B, C, q * Wb + P)
    tail[..., : q * Wb] = lp.reshape(B, C, HWp)[..., HWp - q * Wb :]
    band = _right_band(grad, g)
    gblk = grad.new_empty(B, n, C, Wb)
    for b in range(B):
        main = lp[b].as_strided((n - q, C, K), (Wb, HWp, 1))
        torch.bmm(main, band[b, : n - q].transpose(1, 2), out=gblk[b, : n - q])
        last = tail[b].as_strided((q, C, K), (Wb, q * Wb + P, 1))
        torch.bmm(last, band[b, n - q :].transpose(1, 2), out=gblk[b, n - q :])
    return gblk.transpose(1, 2).reshape(B, C, H, Wp)[..., :W]


def _right_band(grad: Tensor, g: _Geometry) -> Tensor:
    """``(B, n, Wb, K)`` band for ``d loss / d right``: ``grad[d, j0 + jj + d] / C`` at ``(jj, jj + d)``.

    Built from ``grad`` laid out as ``(B, H, x, d)`` with zero room for ``x`` up to ``Wp + D - 2`` (past the row's
    end), through a skewed view; see ``_right_gradient``.
    """
    B, H, W, D, Wb, Wp, P = g.B, g.H, g.W, g.D, g.Wb, g.Wp, g.P
    gx = grad.new_zeros(B, H, Wp + P, D)
    torch.mul(grad.permute(0, 2, 3, 1), 1.0 / g.C, out=gx[:, :, :W])
    skew = gx.as_strided((B, H, g.nb, Wb, D), (H * (Wp + P) * D, (Wp + P) * D, Wb * D, D, D + 1))
    band = grad.new_zeros(B, g.n, Wb, g.K)
    _band_view(band, g).copy_(skew)
    return band


# ----------------------------------------------------------------------------------------------------------------
# Banded correlation of channels_last maps
# ----------------------------------------------------------------------------------------------------------------


def _flat_block_width(W: int) -> int:
    """Row block width for ``_FlatBandCorrelation``: the least row padding (a copy), then nearest 8 pixels.

    Narrow ``(8, C) @ (C, 8 + D - 1)`` products waste less on the halo than 24-pixel blocks and still run near
    matmul speed (measured: docs/benchmarks.md, ops).
    """
    if W <= 8:
        return W
    return min(range(4, 17), key=lambda wb: (-(-W // wb) * wb, abs(wb - 8), wb))


class _FlatGeometry:
    """NHWC maps read as one flat sequence of ``N = B * H * Wp`` pixels of ``C`` channels (rows zero-padded to
    ``Wp``, a multiple of ``Wb``), cut into ``nblk = N / Wb`` blocks. Displacements ``d = lo .. hi`` (``D``);
    block ``k`` of left pixels meets the ``K = Wb + D - 1`` right pixels from ``k * Wb - hi``."""

    def __init__(self, B: int, C: int, H: int, W: int, lo: int, hi: int, Wb: int) -> None:
        self.B, self.C, self.H, self.W, self.lo, self.hi, self.Wb = B, C, H, W, lo, hi, Wb
        self.Wp = -(-W // Wb) * Wb
        self.N = B * H * self.Wp
        self.nblk = self.N // Wb
        self.D = hi - lo + 1
        self.K = Wb + self.D - 1

    def rows(self, x: Tensor) -> Tensor:
        """``(N, C)`` contiguous pixels of a channels_last ``(B, C, H, W)`` map (a view unless rows need padding)."""
        rows = x.permute(0, 2, 3, 1)
        if self.Wp != self.W:
            rows = F.pad(rows, (0, 0, 0, self.Wp - self.W))
        return rows.reshape(self.N, self.C)

    def windows(self, src: Tensor, start: int) -> list[tuple[int, int, Tensor]]:
        """``(first block, end block, (n, K, C) windows)`` covering every block: window ``k`` is the ``K`` pixels of
        ``src`` ``(N, C)`` from ``k * Wb + start``, zeros outside ``[0, N)``.

        Windows lie ``Wb`` pixels apart in the flat sequence, so inside the map they are strided views, one ``bmm``
        for all of them; only the few that reach past either end come from small zero-padded copies.
        """
        N, C, K, Wb, nblk = self.N, self.C, self.K, self.Wb, self.nblk
        head = min(nblk, max(0, -(start // Wb)))  # windows starting before pixel 0: ceil(-start / Wb)
        tail = max(head, min(nblk, (N - K - start) // Wb + 1))  # first window ending past pixel N - 1
        parts = []
        for a, b in ((0, head), (tail, nblk)):
            if a < b:  # pixels [a * Wb + start, (b - 1) * Wb + start + K) through a zero-padded copy
                first, end = a * Wb + start, (b - 1) * Wb + start + K
                buf = src.new_zeros(end - first, C)
                lo, hi = max(first, 0), min(end, N)
                buf[lo - first : hi - first] = src[lo:hi]
                parts.append((a, b, buf.as_strided((b - a, K, C), (Wb * C, C, 1))))
        if head < tail:
            offset = src.storage_offset() + (head * Wb + start) * C
            parts.append((head, tail, src.as_strided((tail - head, K, C), (Wb * C, C, 1), offset)))
        return parts

    def band(self, prod: Tensor) -> Tensor:
        """``(B * H, Wp / Wb, Wb, D)`` view of products ``(nblk, Wb, K)`` at ``j = i + e``, diagonal ``e``."""
        nb, Wb, K = self.Wp // self.Wb, self.Wb, self.K
        return prod.as_strided((self.B * self.H, nb, Wb, self.D), (nb * Wb * K, Wb * K, K + 1, 1))

    def scale(self, device: torch.device, dtype: torch.dtype) -> Tensor:
        """``(Wp / Wb, Wb, D)``: ``1 / C`` where pixel ``x`` of a row has its partner ``x - d`` inside the row, else
        0; index ``e = hi - d``."""
        x = torch.arange(self.Wp, device=device).view(-1, self.Wb, 1)
        src = x - (self.hi - torch.arange(self.D, device=device))
        inside = (src >= 0) & (src < self.W)
        return inside.to(dtype) * (1.0 / self.C)


def _flat_correlation(left: Tensor, right: Tensor, lo: int, hi: int, Wb: int) -> Tensor:
    """``(B, D, H, W)`` channels_last: ``mean_c left(x) * right(x - d)`` for ``d = lo .. hi`` (channel ``d - lo``),
    0 where ``x - d`` leaves the row; ``left``, ``right`` channels_last ``(B, C, H, W)``."""
    nhwc = torch.channels_last
    return _FlatBandCorrelation.apply(
        left.contiguous(memory_format=nhwc), right.contiguous(memory_format=nhwc), lo, hi, Wb
    )


class _FlatBandCorrelation(torch.autograd.Function):
    """Banded correlation of channels_last maps (see ``_FlatGeometry``).

    With channels innermost the whole batch is one flat sequence of pixels: left blocks ``(Wb, C)`` and right windows
    ``(K, C)`` start ``Wb`` pixels apart everywhere, so one ``bmm`` covers all blocks; windows crossing a row's end
    read the neighbouring row, and exactly those products are masked. Both gradients come out of their ``bmm``
    already in NHWC order.
    """

    @staticmethod
    def forward(ctx, left: Tensor, right: Tensor, lo: int, hi: int, Wb: int) -> Tensor:  # type: ignore[override]
        B, C, H, W = left.shape
        g = _FlatGeometry(B, C, H, W, lo, hi, Wb)
        lp, rp = g.rows(left), g.rows(right)
        blocks = lp.view(g.nblk, Wb, C)
        prod = left.new_empty(g.nblk, Wb, g.K)
        for a, b, win in g.windows(rp, -hi):
            torch.bmm(blocks[a:b], win.transpose(1, 2), out=prod[a:b])
        scale = g.scale(left.device, left.dtype)
        out = torch.mul(g.band(prod), scale).reshape(B, H, g.Wp, g.D)[:, :, :W].flip(-1)  # e = hi - d -> d - lo
        ctx.save_for_backward(lp, rp, scale)
        ctx.geometry = g
        return out.permute(0, 3, 1, 2)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        lp, rp, scale = ctx.saved_tensors
        g = ctx.geometry
        C, Wb, K, D = g.C, g.Wb, g.K, g.D
        ge = grad.permute(0, 2, 3, 1).flip(-1)  # (B, H, W, D), index e
        if g.Wp != g.W:
            ge = F.pad(ge, (0, 0, 0, g.Wp - g.W))
        ge = ge.reshape(g.B * g.H, -1, Wb, D).mul_(scale)  # masked and scaled like the forward
        grad_left = grad_right = None
        if ctx.needs_input_grad[0]:
            # d left block (Wb, C) = band (Wb, K) @ its right window (K, C).
            gprod = grad.new_zeros(g.nblk, Wb, K)
            g.band(gprod).copy_(ge)
            glp = grad.new_empty(g.nblk, Wb, C)
            for a, b, win in g.windows(rp, -g.hi):
                torch.bmm(gprod[a:b], win, out=glp[a:b])
            grad_left = _unflatten_rows(glp, g)
        if ctx.needs_input_grad[1]:
            # Right pixel p meets left pixels p + d: a forward-looking left window from k * Wb + lo per block, and a
            # band holding grad(p + d, d) at (jj, jj + d - lo), read through a skewed view of the flat gradient.
            pre, post = max(-g.lo, 0), max(g.hi, 0)
            gx = grad.new_zeros(pre + g.N + post, D)
            gx[pre : pre + g.N] = ge.reshape(g.N, D).flip(-1)  # index d - lo
            skew = gx.as_strided((g.nblk, Wb, D), (Wb * D, D, D + 1), (pre + g.lo) * D)
            band = grad.new_zeros(g.nblk, Wb, K)
            band.as_strided((g.nblk, Wb, D), (Wb * K, K + 1, 1)).copy_(skew)
            grp = grad.new_empty(g.nblk, Wb, C)
            for a, b, win in g.windows(lp, g.lo):
                torch.bmm(band[a:b], win, out=grp[a:b])
            grad_right = _unflatten_rows(grp, g)
        return grad_left, grad_right, None, None, None


def _unflatten_rows(blocks: Tensor, g: _FlatGeometry) -> Tensor:
    """``(B, C, H, W)`` channels_last view of per-pixel rows ``(nblk, Wb, C)``, row padding dropped."""
    return blocks.view(g.B, g.H, g.Wp, g.C)[:, :, : g.W].permute(0, 3, 1, 2)


# ----------------------------------------------------------------------------------------------------------------
# Two-sided local correlation
# ----------------------------------------------------------------------------------------------------------------


# local_correlation uses a banded matmul from this many channels on; below it, per-channel plane products
# (the crossover measured: docs/benchmarks.md, ops).
_LOCAL_MATMUL_MIN_CHANNELS = 16


def local_correlation(left: Tensor, right: Tensor, radius: int = 2) -> Tensor:
    """Two-sided 1-D correlation in a small window (ESNet's FMM, after warping the right features).

    Args:
        left, right: ``(B, C, H, W)`` float feature maps of one shape and dtype.
        radius: ``R``; displacements ``d = -R .. R`` pixels.

    Returns:
        ``(B, 2R + 1, H, W)``; channel ``k`` is ``d = k - R``:
        ``out[:, k, y, x] = mean_c left[:, c, y, x] * right[:, c, y, x - d]``, 0 where ``x - d`` is outside ``[0, W)``.
    """
    _check_feature_pair(left, right, "local_correlation")
    check_count(radius, "radius", minimum=0)
    if radius == 0:
        return (left * right).mean(1, keepdim=True)
    if exporting():
        return _shifted_correlation(left, right, -radius, radius)
    C, W = left.shape[1], left.shape[-1]
    if C < _LOCAL_MATMUL_MIN_CHANNELS:
        return _local_planes(left, right, radius)
    if is_nhwc(left) or is_nhwc(right):
        # The banded matmul in the flat NHWC layout, not 2R + 1 product-and-sum passes: docs/benchmarks.md, ops.
        return _flat_correlation(left, right, -radius, radius, _flat_block_width(W))
    # With left shifted right by R and right zero-extended by R, channel k is the one-sided displacement k:
    # l'(x + R) . r'(x + R - k) = l(x) . r(x - (k - R)), and one-sided masking is exactly "x - d < 0".
    vol = correlation(F.pad(left, (radius, 0)), F.pad(right, (0, radius)), 2 * radius + 1)
    return vol[..., radius : radius + W]


def _local_planes(left: Tensor, right: Tensor, radius: int) -> Tensor:
    """``local_correlation`` for few channels (images), any layout: per displacement, one multiply-add per channel
    over whole planes (NCHW, a small copy for a channels_last image), on the overlapping columns only.

    A matmul over 3 channels is no faster than plain products, and channel reductions over an innermost axis of 3
    (NHWC) run several times slower than plane arithmetic (docs/benchmarks.md, ops). The backward is written out
    too: autograd through the in-place accumulation would clone the output per step.
    """
    return _LocalPlanes.apply(left.contiguous(), right.contiguous(), radius)


def _shifts(W: int, radius: int) -> list[tuple[int, int, int, int]]:
    """``(channel k, d, lo, hi)`` for ``d = -R .. R``: columns ``lo .. hi - 1`` have their partner ``x - d``."""
    spans = [(k, k - radius, max(k - radius, 0), min(W, W + k - radius)) for k in range(2 * radius + 1)]
    return [(k, d, lo, hi) for k, d, lo, hi in spans if lo < hi]


class _LocalPlanes(torch.autograd.Function):
    @staticmethod
    def forward(ctx, lp: Tensor, rp: Tensor, radius: int) -> Tensor:  # type: ignore[override]
        B, C, H, W = lp.shape
        out = lp.new_zeros(B, 2 * radius + 1, H, W)
        for k, d, lo, hi in _shifts(W, radius):
            acc = out[:, k, :, lo:hi]
            for c in range(C):
                acc.addcmul_(lp[:, c, :, lo:hi], rp[:, c, :, lo - d : hi - d])
        ctx.save_for_backward(lp, rp)
        ctx.radius = radius
        return out.mul_(1.0 / C)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        lp, rp = ctx.saved_tensors
        C, W = lp.shape[1], lp.shape[-1]
        g = grad.contiguous() * (1.0 / C)
        gl, gr = torch.zeros_like(lp), torch.zeros_like(rp)
        for k, d, lo, hi in _shifts(W, ctx.radius):
            gk = g[:, k, :, lo:hi]
            for c in range(C):
                gl[:, c, :, lo:hi].addcmul_(gk, rp[:, c, :, lo - d : hi - d])
                gr[:, c, :, lo - d : hi - d].addcmul_(gk, lp[:, c, :, lo:hi])
        return gl, gr, None
