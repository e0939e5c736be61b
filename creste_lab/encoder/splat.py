"""Lift-splat ``f_splat``: image features at predicted depth → the BEV grid (LSS-style named steps).

The forward pass is split into the named geometric steps of lift-splat-shoot:

1. :func:`make_frustum` — every feature pixel ``(u, v)`` (pixel *centres*, ``j + 0.5``) at every depth
   bin centre ``d`` as the homogeneous pixel-depth vector ``[u·d, v·d, d]``;
2. :func:`frustum_to_ego` — the reference's 4×4 ``p2p`` (``geometry.pixel_to_lidar_matrix`` at the
   feature downsample) maps them to ego (LiDAR) xyz, metres;
3. a *lift* — either the paper's **depth-distribution lift** (every pixel's feature spread over its ray
   with the softmax depth probabilities, LSS) or the reference's **expected-depth lift** (one point per
   pixel at the expected depth, reference §3.4);
4. a *splat* — pooling into the :class:`~creste_lab.geometry.BevGrid`:
   sum pooling for the depth-distribution lift, the reference's bilinear soft splat in "mean" mode for
   the expected-depth lift.

Every pooling has a fast kernel and a slow, obviously-correct reference (Python loops) beside it;
``tests/encoder/test_splat.py`` asserts equal values and gradients.

**The one rule for points outside the grid.** A *contribution* — one depth bin's point in the
depth-distribution lift, or one of the four bilinear corner votes of a point in the soft splat — is
kept if and only if its integer cell ``(row, col)`` lies in ``[0, rows) × [0, cols)`` **and** the
point's ego ``z`` lies in ``[z_min_m, z_max_m)`` **and** the point is finite. Dropped contributions add
nothing anywhere (no clamping to the border, no renormalisation of the kept weights). Cells come from
:meth:`BevGrid.world_to_cell` / :meth:`BevGrid.lidar_to_map_matrix` only (``row = (x_max − x)/res``,
``col = (y_max − y)/res``); a point's bilinear corners are the cells whose centres surround it.

**No cross-batch leakage.** Batch element ``b`` only ever writes rows ``b·cells … (b+1)·cells − 1`` of
the pooled matrix (the sparse matrices are block-diagonal by construction), tested by perturbing one
element.

Departures from the reference: pixel centres ``j + 0.5`` (the reference lifts integer ``u, v``), bin
centres for the depth values (not ``linspace(min, max, n)``), and the depth-distribution lift (the
reference only has the expected-depth one).
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from creste_lab.geometry import BevGrid

__all__ = [
    "DepthBins",
    "make_frustum",
    "frustum_to_ego",
    "DepthLiftPlan",
    "build_depth_lift_plan",
    "depth_lift_splat",
    "depth_lift_splat_reference",
    "depth_lift_cells",
    "depth_lift_splat_index_add",
    "depth_lift_splat_cumsum",
    "expected_points",
    "block_nearest_depth",
    "anchor_lift_depth",
    "soft_splat",
    "soft_splat_reference",
    "SoftSplatResult",
    "ground_sample",
    "ground_sample_reference",
]

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# Depth bins
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DepthBins:
    """Uniform ("UD") depth discretisation: ``num`` bins of equal width between ``min_m`` and ``max_m``.

    Example:
        >>> b = DepthBins(0.3, 25.6, 128)
        >>> round(float(b.centres()[0]), 4), b.bin_of(torch.tensor([0.0, 0.31, 30.0])).tolist()
        (0.3988, [-1, 0, -1])
    """

    min_m: float = 0.3
    """Near edge of bin 0, metres (the reference's 300 mm)."""
    max_m: float = 25.6
    """Far edge of the last bin, metres (the reference's 25 600 mm)."""
    num: int = 128
    """Number of bins."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_m < self.max_m:
            raise ValueError(f"DepthBins: need 0 <= min_m < max_m, got {self.min_m}, {self.max_m}")
        if self.num < 2:
            raise ValueError(f"DepthBins.num must be >= 2, got {self.num}")

    @property
    def size_m(self) -> float:
        """Bin width, metres."""
        return (self.max_m - self.min_m) / self.num

    def centres(self, dtype: torch.dtype = torch.float32) -> Tensor:
        """(num,) bin centres, metres (metric depth = softmax-weighted mean of these)."""
        return self.min_m + (torch.arange(self.num, dtype=torch.float64) + 0.5).to(dtype) * self.size_m

    def bin_of(self, depth_m: Tensor) -> Tensor:
        """Integer bin of each depth (``floor((d − min)/size)``); −1 where ``d <= 0``, non-finite or out of range."""
        b = torch.floor((depth_m - self.min_m) / self.size_m)
        bad = ~torch.isfinite(depth_m) | (depth_m <= 0) | (b < 0) | (b >= self.num)
        return torch.where(bad, torch.full_like(b, -1), b).long()

    def expected_depth(self, probs: Tensor, dim: int = 1) -> Tensor:
        """Metric depth (m) as the probability-weighted mean of the bin centres along ``dim``."""
        shape = [1] * probs.ndim
        shape[dim] = self.num
        return (probs * self.centres(probs.dtype).to(probs.device).view(shape)).sum(dim)


# --------------------------------------------------------------------------------------------
# Geometry: frustum → ego
# --------------------------------------------------------------------------------------------


def make_frustum(height: int, width: int, depths_m: Tensor) -> Tensor:
    """Homogeneous pixel-depth vectors of a feature grid.

    Args:
        height: feature-grid rows ``H``.
        width: feature-grid columns ``W``.
        depths_m: (D,) depths, metres (e.g. :meth:`DepthBins.centres`).

    Returns:
        (H, W, D, 3) ``[u·d, v·d, d]`` with ``u = col + 0.5`` and ``v = row + 0.5`` (pixel centres).
    """
    d = depths_m.reshape(1, 1, -1)
    v = (torch.arange(height, dtype=depths_m.dtype) + 0.5).view(-1, 1, 1).expand(height, width, d.shape[-1])
    u = (torch.arange(width, dtype=depths_m.dtype) + 0.5).view(1, -1, 1).expand(height, width, d.shape[-1])
    dd = d.expand(height, width, -1)
    return torch.stack([u * dd, v * dd, dd], -1)


def frustum_to_ego(frustum: Tensor, p2p: Tensor) -> Tensor:
    """Map pixel-depth vectors to ego (LiDAR) xyz with the reference's ``p2p``.

    Args:
        frustum: (..., 3) ``[u·d, v·d, d]`` (any leading shape, shared by the batch).
        p2p: (B, 4, 4) pixel → LiDAR matrices for the feature grid.

    Returns:
        (B, ..., 3) points in the ego frame, metres.
    """
    if p2p.ndim != 3 or p2p.shape[-2:] != (4, 4):
        raise ValueError(f"frustum_to_ego: p2p must be (B, 4, 4), got {tuple(p2p.shape)}")
    flat = frustum.reshape(-1, 3).to(p2p.dtype)
    pts = torch.einsum("bij,nj->bni", p2p[:, :3, :3], flat) + p2p[:, None, :3, 3]
    return pts.reshape((p2p.shape[0],) + frustum.shape)


def _cells_rowcol(grid: BevGrid, points: Tensor) -> tuple[Tensor, Tensor]:
    """Continuous (row, col) of (..., 3) ego points through the grid's own ``lidar_to_map_matrix``."""
    M = torch.as_tensor(grid.lidar_to_map_matrix(), dtype=points.dtype, device=points.device)
    col = points @ M[0, :3] + M[0, 3]
    row = points @ M[1, :3] + M[1, 3]
    return row, col


def _keep(grid: BevGrid, row_i: Tensor, col_i: Tensor, z: Tensor, z_range_m: tuple[float, float]) -> Tensor:
    """The one rule: integer cell inside the grid, z in [z_min, z_max), finite."""
    return (
        (row_i >= 0) & (row_i < grid.rows) & (col_i >= 0) & (col_i < grid.cols)
        & (z >= z_range_m[0]) & (z < z_range_m[1]) & torch.isfinite(z)
    )  # fmt: skip


# --------------------------------------------------------------------------------------------
# Depth-distribution lift: plan + fast sparse kernel
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DepthLiftPlan:
    """Precomputed sparse scatter of a depth-distribution lift for fixed cameras (one per calibration).

    The pooled BEV is linear in the features once the probabilities are fixed:
    ``bev[b, cell, c] = Σ_p W_b[cell, p] · feat[b, p, c]`` with
    ``W_b[cell, p] = Σ_{d : cell(p, d) = cell} prob[b, p, d]``. The plan stores, for the kept (p, d)
    pairs, which sparse entry of the block-diagonal ``W`` (B·cells × B·N, CSR) each adds into; the
    forward is one ``index_add_`` of B·N·D scalars plus one sparse × dense matmul, so the
    N·D·C outer product that ``index_add_`` and the cumsum trick materialise never exists.
    """

    batch: int
    """B the plan was built for."""
    height: int
    """Feature rows H."""
    width: int
    """Feature columns W (N = H·W pixels)."""
    num_bins: int
    """Depth bins D."""
    grid: BevGrid
    """Target grid (cells = rows·cols)."""
    src: Tensor
    """(K,) int64 flat index ``(b·N + p)·D + d`` of every kept (pixel, bin) pair, sorted by entry."""
    entry: Tensor
    """(K,) int64 sparse entry of ``W`` each kept pair adds into."""
    crow: Tensor
    """(B·cells + 1,) int64 CSR row pointers of ``W``."""
    col: Tensor
    """(E,) int64 CSR column (global pixel ``b·N + p``) of each entry."""
    crow_t: Tensor
    """(B·N + 1,) int64 CSR row pointers of ``Wᵀ``."""
    col_t: Tensor
    """(E,) int64 CSR columns (global cell) of ``Wᵀ``."""
    perm_t: Tensor
    """(E,) int64: entry ``k`` of ``Wᵀ`` is entry ``perm_t[k]`` of ``W``."""

    @property
    def num_entries(self) -> int:
        """Non-zeros E of ``W``."""
        return int(self.col.numel())


def _pair_cells(p2p: Tensor, height: int, width: int, bins: DepthBins, grid: BevGrid, z_range_m: tuple[float, float]) -> tuple[Tensor, Tensor]:
    """(B, N·D) flat cell index of every (pixel, bin) point and its keep mask (float64 geometry)."""
    fr = make_frustum(height, width, bins.centres(torch.float64))
    pts = frustum_to_ego(fr, p2p.detach().to(torch.float64).cpu())  # (B, H, W, D, 3)
    row, col = _cells_rowcol(grid, pts)
    ri, ci = torch.floor(row), torch.floor(col)
    keep = _keep(grid, ri, ci, pts[..., 2], z_range_m) & torch.isfinite(row) & torch.isfinite(col)
    cell = torch.where(keep, ri * grid.cols + ci, torch.zeros_like(ri)).long()
    B = p2p.shape[0]
    return cell.reshape(B, -1), keep.reshape(B, -1)


def build_depth_lift_plan(
    p2p: Tensor, height: int, width: int, bins: DepthBins, grid: BevGrid, z_range_m: tuple[float, float] = (-2.0, 1.0)
) -> DepthLiftPlan:
    """Precompute the sparse scatter of :func:`depth_lift_splat` for a batch of cameras.

    Args:
        p2p: (B, 4, 4) pixel → ego matrices at feature resolution.
        height: feature rows H.
        width: feature columns W.
        bins: the depth bins (points sit at bin centres).
        grid: the BEV grid.
        z_range_m: kept ego heights ``[z_min, z_max)``, metres.

    Returns:
        A :class:`DepthLiftPlan` (rebuild it when a calibration changes).
    """
    B, N, D = p2p.shape[0], height * width, bins.num
    cells = grid.rows * grid.cols
    cell, keep = _pair_cells(p2p, height, width, bins, grid, z_range_m)
    b_idx = torch.arange(B).view(B, 1).expand(B, N * D)
    pd = torch.arange(N * D).view(1, -1).expand(B, -1)
    k = keep.reshape(-1)
    g_cell = (b_idx * cells + cell).reshape(-1)[k]
    g_pix = (b_idx * N + pd // D).reshape(-1)[k]
    src = (b_idx * (N * D) + pd).reshape(-1)[k]
    key = g_cell * (B * N) + g_pix  # row-major key of the (cell, pixel) entry
    order = torch.argsort(key, stable=True)
    key, src = key[order], src[order]
    uniq, entry = torch.unique_consecutive(key, return_inverse=True)
    rows, cols = uniq // (B * N), uniq % (B * N)
    crow = torch.zeros(B * cells + 1, dtype=torch.int64)
    crow[1:] = torch.cumsum(torch.bincount(rows, minlength=B * cells), 0)
    perm_t = torch.argsort(cols * (B * cells) + rows, stable=True)
    crow_t = torch.zeros(B * N + 1, dtype=torch.int64)
    crow_t[1:] = torch.cumsum(torch.bincount(cols, minlength=B * N), 0)
    log.debug("depth-lift plan: %d kept pairs of %d, %d sparse entries", src.numel(), B * N * D, uniq.numel())
    return DepthLiftPlan(B, height, width, D, grid, src, entry, crow, cols, crow_t, rows[perm_t].contiguous(), perm_t)


def _csr(crow: Tensor, col: Tensor, values: Tensor, size: tuple[int, int]) -> Tensor:
    """A CSR matrix on a plan's (already valid) pattern; torch's "beta" and invariant-check warnings muted."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, col, values, size, check_invariants=False)


class _SparseLift(torch.autograd.Function):
    """bev = W(prob) @ feat with an explicit backward (sampled dense-dense product for ∂W)."""

    @staticmethod
    def forward(ctx, prob_flat: Tensor, feat: Tensor, plan: DepthLiftPlan) -> Tensor:  # type: ignore[override]
        E = plan.num_entries
        cells = plan.grid.rows * plan.grid.cols
        w = torch.zeros(E, dtype=prob_flat.dtype).index_add_(0, plan.entry, prob_flat[plan.src])
        W = _csr(plan.crow, plan.col, w, (plan.batch * cells, feat.shape[0]))
        ctx.save_for_backward(w, feat)
        ctx.plan = plan
        ctx.n_prob = prob_flat.numel()
        return W @ feat

    @staticmethod
    def backward(ctx, grad_out: Tensor):  # type: ignore[override]
        w, feat = ctx.saved_tensors
        plan: DepthLiftPlan = ctx.plan
        grad_out = grad_out.contiguous()
        cells = plan.grid.rows * plan.grid.cols
        g_prob = g_feat = None
        if ctx.needs_input_grad[1]:
            WT = _csr(plan.crow_t, plan.col_t, w[plan.perm_t], (feat.shape[0], plan.batch * cells))
            g_feat = WT @ grad_out
        if ctx.needs_input_grad[0]:
            # ∂L/∂W[cell, p] = Σ_c ∂L/∂bev[cell, c] · feat[p, c], needed only on W's pattern.
            pattern = _csr(plan.crow, plan.col, torch.zeros_like(w), (plan.batch * cells, feat.shape[0]))
            g_w = torch.sparse.sampled_addmm(pattern, grad_out, feat.t().contiguous()).values()
            g_prob = torch.zeros(ctx.n_prob, dtype=w.dtype)
            g_prob[plan.src] = g_w[plan.entry]  # each (p, d) pair feeds exactly one entry
        return g_prob, g_feat, None


def _check_lift_inputs(probs: Tensor, feats: Tensor) -> tuple[int, int, int, int, int]:
    if probs.ndim != 4 or feats.ndim != 4:
        raise ValueError(f"depth lift: probs must be (B, D, H, W) and feats (B, C, H, W), got {tuple(probs.shape)}, {tuple(feats.shape)}")
    B, D, H, W = probs.shape
    if feats.shape[0] != B or feats.shape[2:] != (H, W):
        raise ValueError(f"depth lift: feats {tuple(feats.shape)} do not match probs {tuple(probs.shape)}")
    return B, D, H, W, feats.shape[1]


def _to_bev(pooled: Tensor, B: int, grid: BevGrid) -> Tensor:
    """(B·cells, C) → (B, C, rows, cols)."""
    return pooled.reshape(B, grid.rows, grid.cols, -1).permute(0, 3, 1, 2)


def depth_lift_splat(probs: Tensor, feats: Tensor, plan: DepthLiftPlan) -> Tensor:
    """Depth-distribution lift + sum-pool splat (LSS) with the precomputed sparse scatter.

    ``bev[b, :, cell] = Σ_{p, d kept, cell(p, d) = cell} probs[b, d, p] · feats[b, :, p]``.

    Args:
        probs: (B, D, H, W) depth probabilities (softmax over D).
        feats: (B, C, H, W) per-pixel features.
        plan: from :func:`build_depth_lift_plan` for the same B, H, W, D.

    Returns:
        (B, C, rows, cols) pooled BEV features (a channels-last view; call ``.contiguous()`` if needed).
    """
    B, D, H, W, C = _check_lift_inputs(probs, feats)
    if (plan.batch, plan.num_bins, plan.height, plan.width) != (B, D, H, W):
        raise ValueError(f"depth_lift_splat: plan is for (B, D, H, W) = {(plan.batch, plan.num_bins, plan.height, plan.width)}, got {(B, D, H, W)}")
    # torch's CPU sparse matmul has no bf16 kernel: under autocast the pooling runs in fp32.
    dtype = torch.promote_types(probs.dtype, feats.dtype) if probs.dtype != torch.bfloat16 and feats.dtype != torch.bfloat16 else torch.float32
    with torch.autocast("cpu", enabled=False):
        prob_flat = probs.to(dtype).permute(0, 2, 3, 1).reshape(-1)  # (b, p, d) order
        feat = feats.to(dtype).permute(0, 2, 3, 1).reshape(B * H * W, C)
        return _to_bev(_SparseLift.apply(prob_flat, feat, plan), B, plan.grid)


def depth_lift_cells(
    p2p: Tensor, height: int, width: int, bins: DepthBins, grid: BevGrid, z_range_m: tuple[float, float] = (-2.0, 1.0)
) -> tuple[Tensor, Tensor]:
    """(B, N·D) flat cell of every (pixel, bin) point and the keep mask of the one rule (float64 geometry).

    The baselines take this precomputed, so benchmarks time the pooling alone, as for the plan.
    """
    return _pair_cells(p2p, height, width, bins, grid, z_range_m)


def _kept_volume(probs: Tensor, feats: Tensor, cells_keep: tuple[Tensor, Tensor], grid: BevGrid) -> tuple[Tensor, Tensor, int]:
    """The baselines' shared first step: materialise ``probs ⊗ feats`` (B·N·D, C), keep the kept rows.

    Returns:
        ``(rows (K, C), flat target cell of each row in [0, B·cells), B)``.
    """
    B, D, H, W, C = _check_lift_inputs(probs, feats)
    cell, keep = cells_keep
    if cell.shape != (B, H * W * D) or keep.shape != cell.shape:
        raise ValueError(f"depth lift: cells must be (B, N·D) = {(B, H * W * D)}, got {tuple(cell.shape)}")
    vol = probs.permute(0, 2, 3, 1).reshape(B, H * W, D, 1) * feats.permute(0, 2, 3, 1).reshape(B, H * W, 1, C)
    vol = vol.reshape(B * H * W * D, C)
    k = keep.reshape(-1)
    target = (torch.arange(B).view(B, 1) * (grid.rows * grid.cols) + cell).reshape(-1)[k]
    return vol[k], target, B


def depth_lift_splat_index_add(probs: Tensor, feats: Tensor, cells_keep: tuple[Tensor, Tensor], grid: BevGrid) -> Tensor:
    """The same pooling as a filtered ``index_add_`` over the materialised (kept pairs × C) outer product.

    This is the benchmark baseline (and a second reference): like LSS it materialises the whole
    (B·N·D, C) volume ``probs ⊗ feats``, filters the kept rows and adds each into its cell.
    ``cells_keep`` comes from :func:`depth_lift_cells`.
    """
    x, target, B = _kept_volume(probs, feats, cells_keep, grid)
    out = torch.zeros(B * grid.rows * grid.cols, x.shape[1], dtype=x.dtype).index_add_(0, target, x)
    return _to_bev(out, B, grid)


def depth_lift_splat_cumsum(probs: Tensor, feats: Tensor, cells_keep: tuple[Tensor, Tensor], grid: BevGrid) -> Tensor:
    """The same pooling with LSS's cumsum trick (sort by cell, cumulative sum, differences at boundaries).

    Kept as the benchmark baseline the issue names; it is also exact up to fp32 cumsum rounding,
    which is why LSS's ``QuickCumsum`` exists.
    """
    x, ranks, B = _kept_volume(probs, feats, cells_keep, grid)
    order = torch.argsort(ranks)
    x, ranks = x[order], ranks[order]
    x = x.cumsum(0)
    last = torch.ones(x.shape[0], dtype=torch.bool)
    last[:-1] = ranks[1:] != ranks[:-1]
    x, ranks = x[last], ranks[last]
    x = torch.cat((x[:1], x[1:] - x[:-1]))
    out = torch.zeros(B * grid.rows * grid.cols, x.shape[1], dtype=x.dtype)
    out[ranks] = x
    return _to_bev(out, B, grid)


def depth_lift_splat_reference(
    probs: Tensor, feats: Tensor, p2p: Tensor, bins: DepthBins, grid: BevGrid, z_range_m: tuple[float, float] = (-2.0, 1.0)
) -> Tensor:
    """Slow, obviously-correct reference: loop over batch, pixels and bins (tiny inputs only).

    For each pixel ``(v, u)`` and bin ``d`` it computes the ego point ``p2p · [u·d, v·d, d, 1]`` at the
    bin centre, applies the one rule, and adds ``probs[b, d, v, u] · feats[b, :, v, u]`` to the cell.
    """
    B, D, H, W, C = _check_lift_inputs(probs, feats)
    centres = bins.centres(torch.float64)
    M = grid.lidar_to_map_matrix()
    P = p2p.detach().to(torch.float64).cpu().numpy()
    out: list[list[list[Tensor | None]]] = [[[None] * grid.cols for _ in range(grid.rows)] for _ in range(B)]
    for b in range(B):
        for v in range(H):
            for u in range(W):
                for d in range(D):
                    dd = float(centres[d])
                    x = P[b] @ np.array([(u + 0.5) * dd, (v + 0.5) * dd, dd, 1.0])
                    row, col = M[1] @ np.append(x[:3], 1.0), M[0] @ np.append(x[:3], 1.0)
                    ri, ci = int(np.floor(row)), int(np.floor(col))
                    if not (0 <= ri < grid.rows and 0 <= ci < grid.cols and z_range_m[0] <= x[2] < z_range_m[1]):
                        continue
                    term = probs[b, d, v, u] * feats[b, :, v, u]
                    prev = out[b][ri][ci]
                    out[b][ri][ci] = term if prev is None else prev + term
    zero = torch.zeros(C, dtype=feats.dtype)
    return torch.stack([torch.stack([torch.stack([c if c is not None else zero for c in row], -1) for row in img], -2) for img in out])


# --------------------------------------------------------------------------------------------
# Expected-depth lift + bilinear soft splat (the reference's Camera2MapMulti)
# --------------------------------------------------------------------------------------------


def expected_points(depth_m: Tensor, p2p: Tensor) -> Tensor:
    """Lift every feature pixel to one ego point at its (expected) depth.

    Args:
        depth_m: (B, H, W) metric depth per feature pixel, metres.
        p2p: (B, 4, 4) pixel → ego matrices at feature resolution.

    Returns:
        (B, H·W, 3) ego points, metres (row-major pixel order).
    """
    if depth_m.ndim != 3:
        raise ValueError(f"expected_points: depth must be (B, H, W), got {tuple(depth_m.shape)}")
    B, H, W = depth_m.shape
    v = (torch.arange(H, dtype=depth_m.dtype, device=depth_m.device) + 0.5).view(1, H, 1).expand(B, H, W)
    u = (torch.arange(W, dtype=depth_m.dtype, device=depth_m.device) + 0.5).view(1, 1, W).expand(B, H, W)
    hom = torch.stack([u * depth_m, v * depth_m, depth_m], -1).reshape(B, H * W, 3)
    p2p = p2p.to(depth_m.dtype)
    return torch.einsum("bij,bnj->bni", p2p[:, :3, :3], hom) + p2p[:, None, :3, 3]


def block_nearest_depth(depth_m: Tensor, downsample: int, height: int, width: int) -> Tensor:
    """Nearest LiDAR return of every feature pixel's ``downsample``² image block (0 = no return).

    Args:
        depth_m: (B, 1, H, W) sparse depth, metres, 0 = no return.
        downsample: image pixels per feature pixel along each axis.
        height: feature rows (feature pixel ``j`` covers image rows ``[j·ds, (j + 1)·ds)``).
        width: feature columns.

    Returns:
        (B, height, width) the smallest positive depth in each block, 0 where the block has none.

    Example:
        >>> d = torch.zeros(1, 1, 4, 4); d[0, 0, 0, 1], d[0, 0, 1, 0], d[0, 0, 3, 3] = 5.0, 3.0, 7.0
        >>> block_nearest_depth(d, 2, 2, 2)[0].tolist()
        [[3.0, 0.0], [0.0, 7.0]]
    """
    if depth_m.ndim != 4 or depth_m.shape[1] != 1:
        raise ValueError(f"block_nearest_depth: depth must be (B, 1, H, W), got {tuple(depth_m.shape)}")
    if depth_m.shape[-2] < height * downsample or depth_m.shape[-1] < width * downsample:
        raise ValueError(f"block_nearest_depth: a {depth_m.shape[-2]}x{depth_m.shape[-1]} image cannot cover {height}x{width} blocks of {downsample} px")
    d = depth_m[..., : height * downsample, : width * downsample]
    far = torch.where(d > 0, d, torch.full_like(d, math.inf))
    near = -torch.nn.functional.max_pool2d(-far, downsample)
    return torch.where(torch.isfinite(near), near, torch.zeros_like(near))[:, 0]


def anchor_lift_depth(pred_depth_m: Tensor, depth_probs: Tensor, lidar_depth_m: Tensor, bins: DepthBins) -> tuple[Tensor, Tensor]:
    """The ``lift_depth="lidar"`` rule: the lift uses the LiDAR return where a feature pixel has one.

    A pixel is *anchored* when its block's nearest return (:func:`block_nearest_depth`) lies inside the
    depth bins' range. There the expected-depth lift takes that depth and the depth-distribution lift a
    one-hot on its bin; elsewhere both keep the prediction. The depth head is still trained on its own
    losses; through an anchored pixel the lift passes no gradient to it.

    Args:
        pred_depth_m: (B, h, w) predicted metric depth.
        depth_probs: (B, D, h, w) predicted bin probabilities.
        lidar_depth_m: (B, h, w) nearest return per feature pixel, 0 = none.
        bins: the depth bins.

    Returns:
        (depth (B, h, w), probabilities (B, D, h, w)) for the lift.
    """
    if lidar_depth_m.shape != pred_depth_m.shape:
        raise ValueError(f"anchor_lift_depth: LiDAR depth {tuple(lidar_depth_m.shape)} does not match the predicted depth {tuple(pred_depth_m.shape)}")
    b = bins.bin_of(lidar_depth_m)
    anchored = b >= 0
    depth = torch.where(anchored, lidar_depth_m.to(pred_depth_m.dtype), pred_depth_m)
    one_hot = torch.nn.functional.one_hot(b.clamp(min=0), bins.num).permute(0, 3, 1, 2).to(depth_probs.dtype)
    probs = torch.where(anchored[:, None], one_hot, depth_probs)
    return depth, probs


@dataclass(frozen=True)
class SoftSplatResult:
    """Output of the bilinear soft splat."""

    features: Tensor
    """(B, C, rows, cols) weighted mean of the votes per cell (sum / max(weight, 1), the reference's "mean")."""
    density: Tensor
    """(B, 1, rows, cols) total kept bilinear weight per cell."""


def _bilinear_votes(points: Tensor, grid: BevGrid, z_range_m: tuple[float, float]):
    """Corner cells (4, B, N) row/col, weights (4, B, N) and keep masks of every point."""
    row, col = _cells_rowcol(grid, points)
    r, c = row - 0.5, col - 0.5  # cell centres sit at integer + 0.5
    r0, c0 = torch.floor(r.detach()), torch.floor(c.detach())
    fr, fc = r - r0, c - c0
    rows = torch.stack([r0, r0, r0 + 1, r0 + 1])
    cols = torch.stack([c0, c0 + 1, c0, c0 + 1])
    w = torch.stack([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc])
    z = points[..., 2].detach().expand(4, *points.shape[:-1])
    keep = _keep(grid, rows, cols, z, z_range_m) & torch.isfinite(r.detach()) & torch.isfinite(c.detach())
    return rows, cols, w, keep


def soft_splat(points: Tensor, feats: Tensor, grid: BevGrid, z_range_m: tuple[float, float] = (-2.0, 1.0)) -> SoftSplatResult:
    """Bilinear soft splat in "mean" mode (fast: one ``scatter_add`` of all corner votes).

    Each point votes into the 4 cells whose centres surround it with bilinear weights; a cell's feature
    is ``Σ w·f / max(Σ w, 1)`` (the reference's clamp). Gradients flow to the features and, through the
    weights, to the points (hence to the predicted depth).

    Args:
        points: (B, N, 3) ego points, metres.
        feats: (B, C, N) point features, channels first (a feature map ``(B, C, H, W)`` reshaped).
        grid: the BEV grid.
        z_range_m: kept heights ``[z_min, z_max)``.

    Returns:
        :class:`SoftSplatResult`.
    """
    if points.ndim != 3 or points.shape[-1] != 3 or feats.ndim != 3 or feats.shape[0] != points.shape[0] or feats.shape[2] != points.shape[1]:
        raise ValueError(f"soft_splat: need points (B, N, 3) and feats (B, C, N), got {tuple(points.shape)}, {tuple(feats.shape)}")
    B, C, N = feats.shape
    cells = grid.rows * grid.cols
    rows, cols, w, keep = _bilinear_votes(points, grid, z_range_m)
    # Dropped votes go to one dummy row (index B·cells) that is sliced off at the end, so no boolean
    # gather is needed. One scatter_add_ over (4·B·N, C) contiguous rows: torch's CPU index_add_ loops
    # over indices with one tiny parallel op each, which collapses with 2 threads on a busy machine
    # (measured 300-600 ms vs 8 ms here at the paper size).
    dummy = B * cells
    base = (torch.arange(B, device=points.device) * cells).view(1, B, 1)
    target = torch.where(keep, base + rows.long() * grid.cols + cols.long(), torch.full_like(rows, dummy, dtype=torch.long)).reshape(-1)
    wk = torch.where(keep, w, torch.zeros_like(w)).reshape(-1)
    feat_rows = feats.transpose(1, 2).reshape(B * N, C)  # (b·N + n, C)
    src = feat_rows.repeat(4, 1) * wk.unsqueeze(1)
    summed = torch.zeros(dummy + 1, C, dtype=feats.dtype, device=feats.device).scatter_add(0, target.unsqueeze(1).expand(-1, C), src)
    dens = torch.zeros(dummy + 1, dtype=wk.dtype, device=feats.device).index_add_(0, target, wk)[:dummy]
    out = summed[:dummy] / dens.clamp(min=1.0).unsqueeze(1)
    # (B, C, rows, cols) view in channels-last memory order (what oneDNN convolutions prefer).
    bev = out.reshape(B, grid.rows, grid.cols, C).permute(0, 3, 1, 2)
    return SoftSplatResult(bev, dens.reshape(B, 1, grid.rows, grid.cols))


def soft_splat_reference(points: Tensor, feats: Tensor, grid: BevGrid, z_range_m: tuple[float, float] = (-2.0, 1.0)) -> SoftSplatResult:
    """Slow reference of :func:`soft_splat`: a Python loop over batch, points and the 4 corners."""
    B, C, N = feats.shape
    M = torch.as_tensor(grid.lidar_to_map_matrix(), dtype=points.dtype)
    acc: list[list[list[Tensor | None]]] = [[[None] * grid.cols for _ in range(grid.rows)] for _ in range(B)]
    den: list[list[list[Tensor | None]]] = [[[None] * grid.cols for _ in range(grid.rows)] for _ in range(B)]
    for b in range(B):
        for n in range(N):
            p = points[b, n]
            col = M[0, :3] @ p + M[0, 3] - 0.5
            row = M[1, :3] @ p + M[1, 3] - 0.5
            if not (torch.isfinite(row) and torch.isfinite(col)):
                continue
            r0, c0 = int(torch.floor(row)), int(torch.floor(col))
            for ri, ci in ((r0, c0), (r0, c0 + 1), (r0 + 1, c0), (r0 + 1, c0 + 1)):
                if not (0 <= ri < grid.rows and 0 <= ci < grid.cols and z_range_m[0] <= float(p[2].detach()) < z_range_m[1]):
                    continue
                w = (1 - (row - ri).abs()) * (1 - (col - ci).abs())  # bilinear hat weight of this corner
                t = w * feats[b, :, n]
                prev_acc, prev_den = acc[b][ri][ci], den[b][ri][ci]
                acc[b][ri][ci] = t if prev_acc is None else prev_acc + t
                den[b][ri][ci] = w if prev_den is None else prev_den + w
    zc, z1 = torch.zeros(C, dtype=feats.dtype), torch.zeros((), dtype=feats.dtype)
    feat_maps, dens = [], []
    for b in range(B):
        f = torch.stack([torch.stack([a if a is not None else zc for a in row], -1) for row in acc[b]], -2)
        d = torch.stack([torch.stack([a if a is not None else z1 for a in row]) for row in den[b]])
        feat_maps.append(f / d.clamp(min=1.0))
        dens.append(d)
    return SoftSplatResult(torch.stack(feat_maps), torch.stack(dens).unsqueeze(1))


# --------------------------------------------------------------------------------------------
# Backward ground sampling (every cell looks up its own ground point in the image)
# --------------------------------------------------------------------------------------------


def _ground_uvd(p2p: Tensor, grid: BevGrid, ground_z_m: Tensor) -> Tensor:
    """(B, rows, cols, 3) feature-pixel ``u``, ``v`` (pixel centres at ``j + 0.5``) and camera depth of every
    cell's ground point ``(x, y, ground_z)``: the inverse of the lift's ``p2p``."""
    B = p2p.shape[0]
    xy = torch.as_tensor(grid.cell_centres(), dtype=p2p.dtype, device=p2p.device).expand(B, -1, -1, -1)
    pts = torch.cat([xy, ground_z_m.to(p2p.dtype).unsqueeze(-1), torch.ones_like(xy[..., :1])], -1)
    hom = torch.einsum("bij,brcj->brci", torch.linalg.inv(p2p.detach()), pts)
    d = hom[..., 2]
    safe = torch.where(d > 1e-6, d, torch.ones_like(d))
    return torch.stack([hom[..., 0] / safe, hom[..., 1] / safe, d], -1)


def ground_sample(feats: Tensor, p2p: Tensor, grid: BevGrid, ground_z_m: Tensor | float,
                  lift_depth_m: Tensor | None = None, occlusion_ratio: float = 0.7) -> Tensor:  # fmt: skip
    """Each BEV cell takes the feature of the image point where its ground is seen (bilinear), the inverse of a lift.

    A splat places every feature pixel at one depth, so at range, where one feature row spans metres of ground,
    most cells receive nothing and the ones that do receive a feature placed by a depth error. Sampling goes the
    other way, as camera-only BEV methods that project 3D points into the image do: the cell's ground point
    ``(x, y, ground_z)`` is projected by the inverse of ``p2p`` and the feature map is read there. A cell is 0 when
    its ground point is behind the camera or outside the image, and — with ``lift_depth_m`` — when it is hidden:
    the depth seen at that pixel is shorter than ``occlusion_ratio`` × the cell's own depth (something stands in
    front of it).

    Args:
        feats: (B, C, h, w) a feature-pixel map (the semantic head's output).
        p2p: (B, 4, 4) feature pixel ``[u·d, v·d, d, 1]`` → LiDAR xyz (the lift's matrix).
        grid: the BEV grid (LiDAR frame).
        ground_z_m: the ground's z in the LiDAR frame: a float (a flat ground, ``-lidar_height_m``) or (B, rows, cols).
        lift_depth_m: (B, h, w) the depth the lift uses (LiDAR return or prediction), for the visibility test;
            None skips it.
        occlusion_ratio: a cell is hidden when the seen depth is below this fraction of its own depth.

    Returns:
        (B, C, rows, cols), 0 where a cell's ground is not seen.

    Raises:
        ValueError: on mismatched shapes.
    """
    if feats.ndim != 4 or p2p.shape != (feats.shape[0], 4, 4):
        raise ValueError(f"ground_sample: need feats (B, C, h, w) and p2p (B, 4, 4), got {tuple(feats.shape)}, {tuple(p2p.shape)}")
    B, C, h, w = feats.shape
    if not isinstance(ground_z_m, Tensor):
        ground_z_m = torch.full((B, grid.rows, grid.cols), float(ground_z_m), dtype=p2p.dtype, device=p2p.device)
    if ground_z_m.shape != (B, grid.rows, grid.cols):
        raise ValueError(f"ground_sample: ground_z_m must be a float or (B, {grid.rows}, {grid.cols}), got {tuple(ground_z_m.shape)}")
    if lift_depth_m is not None and lift_depth_m.shape != (B, h, w):
        raise ValueError(f"ground_sample: lift_depth_m must be (B, {h}, {w}), got {tuple(lift_depth_m.shape)}")
    dt = torch.float64 if feats.dtype == torch.float64 else torch.float32  # half types sample in float32
    uvd = _ground_uvd(p2p.double(), grid, ground_z_m.double())
    u, v, d = uvd.unbind(-1)
    seen = (d > 1e-6) & (u >= 0) & (u <= w) & (v >= 0) & (v <= h)
    coords = torch.stack([u / w * 2 - 1, v / h * 2 - 1], -1)  # align_corners=False: pixel j spans [j, j+1)
    coords = torch.where(seen.unsqueeze(-1), coords, torch.full_like(coords, -2.0)).to(dt)
    out = torch.nn.functional.grid_sample(feats.to(dt), coords, mode="bilinear", padding_mode="border", align_corners=False)
    if lift_depth_m is not None:
        seen_d = torch.nn.functional.grid_sample(lift_depth_m.to(dt).unsqueeze(1), coords, mode="nearest",
                                                 padding_mode="border", align_corners=False)[:, 0]  # fmt: skip
        seen = seen & (seen_d >= occlusion_ratio * d)
    return torch.where(seen.unsqueeze(1), out, torch.zeros_like(out)).to(feats.dtype)


def ground_sample_reference(feats: Tensor, p2p: Tensor, grid: BevGrid, ground_z_m: float,
                            lift_depth_m: Tensor | None = None, occlusion_ratio: float = 0.7) -> Tensor:  # fmt: skip
    """Slow reference of :func:`ground_sample` (flat ground): a Python loop over cells, hand-written bilinear weights
    on pixel centres with the border's clamp, the nearest pixel for the visibility test."""
    B, C, h, w = feats.shape
    out = torch.zeros(B, C, grid.rows, grid.cols, dtype=torch.float64)
    centres = grid.cell_centres()
    for b in range(B):
        inv = np.linalg.inv(p2p[b].detach().double().numpy())
        for r in range(grid.rows):
            for c in range(grid.cols):
                ud, vd, d, _ = inv @ np.array([*centres[r, c], ground_z_m, 1.0])
                if d <= 1e-6:
                    continue
                u, v = ud / d, vd / d
                if not (0 <= u <= w and 0 <= v <= h):
                    continue
                if lift_depth_m is not None:
                    seen_d = float(lift_depth_m[b, min(int(v), h - 1), min(int(u), w - 1)])
                    if seen_d < occlusion_ratio * d:
                        continue
                x, y = min(max(u - 0.5, 0.0), w - 1.0), min(max(v - 0.5, 0.0), h - 1.0)  # in pixel-centre units
                x0, y0 = int(math.floor(x)), int(math.floor(y))
                x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
                fx, fy = x - x0, y - y0
                f = feats[b].double()
                out[b, :, r, c] = ((1 - fx) * (1 - fy) * f[:, y0, x0] + fx * (1 - fy) * f[:, y0, x1]
                                   + (1 - fx) * fy * f[:, y1, x0] + fx * fy * f[:, y1, x1])  # fmt: skip
    return out.to(feats.dtype)
