"""Encoder losses (reference §3.6) as small pure functions.

Each returns a scalar; an empty selection (no valid pixel) returns an exact zero that still has a
graph, so a batch without, say, dynamic objects trains the other terms.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from creste_lab.encoder.splat import DepthBins

__all__ = ["depth_ce_loss", "depth_l1_loss", "distill_loss", "supcon_loss", "dynamic_ce_loss", "dynamic_class_weights", "elevation_loss", "sample_instance_pixels"]


def _zero(x: Tensor) -> Tensor:
    return x.sum() * 0.0


def depth_ce_loss(logits: Tensor, depth_label_m: Tensor, bins: DepthBins, pixel_weight: Tensor | None = None) -> Tensor:
    """Cross-entropy over depth bins on pixels with a label inside the bin range.

    Args:
        logits: (B, D, h, w) depth logits.
        depth_label_m: (B, h, w) dense depth label, metres (0 / out of range = ignored).
        bins: the depth bins the logits are over.
        pixel_weight: optional (B, h, w) weights ≥ 0: the weighted mean over the labelled pixels
            (``None``: the plain mean).
    """
    target = bins.bin_of(depth_label_m)
    valid = target >= 0
    if not valid.any():
        return _zero(logits)
    if pixel_weight is None:
        return F.cross_entropy(logits, target.masked_fill(~valid, -100), ignore_index=-100)
    ce = F.cross_entropy(logits, target.masked_fill(~valid, -100), ignore_index=-100, reduction="none")
    w = pixel_weight.to(ce.dtype) * valid
    return (ce * w).sum() / w.sum().clamp_min(1e-12)


def depth_l1_loss(depth_m: Tensor, depth_label_m: Tensor, bins: DepthBins, beta: float = 0.5, pixel_weight: Tensor | None = None) -> Tensor:
    """Smooth-L1 (β = 0.5 m) between the *metric* predicted depth and the label, on valid pixels
    (weighted mean with ``pixel_weight``, as :func:`depth_ce_loss`)."""
    valid = bins.bin_of(depth_label_m) >= 0
    if not valid.any():
        return _zero(depth_m)
    if pixel_weight is None:
        return F.smooth_l1_loss(depth_m[valid], depth_label_m[valid], beta=beta)
    w = pixel_weight[valid].to(depth_m.dtype)
    return (F.smooth_l1_loss(depth_m[valid], depth_label_m[valid], beta=beta, reduction="none") * w).sum() / w.sum().clamp_min(1e-12)


def distill_loss(pred: Tensor, target: Tensor) -> Tensor:
    """MSE between predicted and teacher PCA features over all finite target elements."""
    valid = torch.isfinite(target)
    if not valid.any():
        return _zero(pred)
    return F.mse_loss(pred[valid], target[valid])


def sample_instance_pixels(labels: Tensor, max_per_instance: int, generator: torch.Generator | None = None) -> Tensor:
    """Indices of at most ``min(median count, max_per_instance)`` pixels per instance (labels > 0).

    Args:
        labels: (M,) int64 instance ids, 0 = ignore.
        max_per_instance: the most pixels kept per instance.
        generator: randomness of the draw.

    Returns:
        (K,) int64 indices into ``labels``.
    """
    idx = (labels > 0).nonzero().squeeze(1)
    if idx.numel() == 0:
        return idx
    ids, counts = torch.unique(labels[idx], return_counts=True)
    cap = int(min(int(counts.median()), max_per_instance))
    perm = idx[torch.randperm(idx.numel(), generator=generator)]
    lab = labels[perm]
    order = torch.argsort(lab, stable=True)
    perm, lab = perm[order], lab[order]
    # rank of each pixel within its instance (after the random shuffle)
    start = torch.zeros_like(lab)
    first = torch.ones_like(lab, dtype=torch.bool)
    first[1:] = lab[1:] != lab[:-1]
    pos = torch.arange(lab.numel())
    start = torch.cummax(torch.where(first, pos, torch.zeros_like(pos)), 0).values
    return perm[(pos - start) < max(cap, 1)]


def supcon_loss(embedding: Tensor, labels: Tensor, valid: Tensor | None = None, *, temperature: float = 0.1,
                max_per_instance: int = 1000, generator: torch.Generator | None = None) -> Tensor:  # fmt: skip
    """Multi-positive supervised contrastive loss (StableRep ``MultiPosConLoss``) on BEV pixels.

    Ids are made unique across the batch (instances of different scenes are negatives of each other);
    each instance contributes at most ``min(median count, max_per_instance)`` pixels. With L2-normalised
    embeddings ``z``: ``logits_ij = z_i·z_j / T`` (self-pairs masked), target ``p_ij = 1[y_i = y_j, i≠j] /
    Σ_j 1[…]``, loss ``= −mean_i Σ_j p_ij log softmax_j(logits_ij)`` over anchors with a positive.
    Unlike the reference, no label mask is cached between calls and no process group is required.

    Args:
        embedding: (B, E, rows, cols).
        labels: (B, rows, cols) int64 instance ids, 0 = empty.
        valid: optional (B, rows, cols) or (rows, cols) bool mask (e.g. the FOV).
        temperature: T of the logits.
        max_per_instance: the most pixels per instance (:func:`sample_instance_pixels`).
        generator: randomness of that draw.
    """
    B, E = embedding.shape[:2]
    lab = labels.long().clone()
    if valid is not None:
        lab = lab * valid.expand_as(lab).long()
    offset = (lab.reshape(B, -1).max() + 1) if lab.numel() else 1
    lab = torch.where(lab > 0, lab + offset * torch.arange(B, device=lab.device).view(B, 1, 1), lab).reshape(-1)
    idx = sample_instance_pixels(lab, max_per_instance, generator)
    if idx.numel() < 2:
        return _zero(embedding)
    z = F.normalize(embedding.permute(0, 2, 3, 1).reshape(-1, E)[idx], dim=1)
    y = lab[idx]
    logits = z @ z.t() / temperature
    eye = torch.eye(len(y), dtype=torch.bool, device=z.device)
    logits = logits.masked_fill(eye, -1e9)
    pos = (y[:, None] == y[None, :]) & ~eye
    npos = pos.sum(1)
    keep = npos > 0
    if not keep.any():
        return _zero(embedding)
    p = pos.float() / npos.clamp(min=1).unsqueeze(1)
    return -(p * F.log_softmax(logits, 1)).sum(1)[keep].mean()


def dynamic_ce_loss(logits: Tensor, classes: Tensor, valid: Tensor | None = None, class_weights: Tensor | None = None) -> Tensor:
    """Cross-entropy on dynamic classes (0 = background is a valid class) inside ``valid`` (the FOV)."""
    target = classes.long()
    if valid is not None:
        target = target.masked_fill(~valid.expand_as(target), -100)
    if not (target >= 0).any():
        return _zero(logits)
    return F.cross_entropy(logits, target, weight=class_weights, ignore_index=-100)


def dynamic_class_weights(counts: Tensor, c: float = 1.02) -> Tensor:
    """Class weights ``w_k = 1 / ln(c + f_k)`` from label counts, ``f_k`` = the class's frequency.

    The ENet weighting (Paszke et al. 2016, §5.2), the bounded form of the reference's
    ``1 / ln(count + 1e-5)`` (reference §3.6): a class that fills every cell gets
    ``1 / ln(1 + c) ≈ 1.4``, an absent or very rare one at most ``1 / ln(c) ≈ 50`` (for c = 1.02).

    Args:
        counts: (K,) cell counts per class (e.g. inside the FOV over the training set).
        c: the smoothing constant (> 1).

    Example:
        >>> w = dynamic_class_weights(torch.tensor([990.0, 10.0]))
        >>> [round(float(x), 2) for x in w]
        [1.43, 33.83]
    """
    if c <= 1.0:
        raise ValueError(f"dynamic_class_weights: c must be > 1, got {c}")
    counts = torch.as_tensor(counts, dtype=torch.float64)
    if counts.ndim != 1 or (counts < 0).any():
        raise ValueError(f"dynamic_class_weights: counts must be a non-negative 1-D tensor, got {tuple(counts.shape)}")
    f = counts / counts.sum().clamp(min=1.0)
    return (1.0 / torch.log(c + f)).float()


def elevation_loss(pred: Tensor, elevation: Tensor, beta: float = 0.2) -> Tensor:
    """Smooth-L1 (β = 0.2) on finite label cells; the label's (min, max) becomes (min, max − min).

    Args:
        pred: (B, 2, rows, cols) predicted (min z, height).
        elevation: (B, 2, rows, cols) label (min z, max z), +inf where unknown.
        beta: the smooth-L1 transition, metres.
    """
    target = torch.stack([elevation[:, 0], elevation[:, 1] - elevation[:, 0]], 1)
    valid = torch.isfinite(elevation).all(1, keepdim=True).expand_as(target)
    if not valid.any():
        return _zero(pred)
    return F.smooth_l1_loss(pred[valid], target[valid], beta=beta)
