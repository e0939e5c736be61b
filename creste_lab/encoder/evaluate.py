"""Evaluation of Θ against labels: the issue's table (depth AbsRel, teacher cosine, elevation MAE, static ARI, dynamic IoU).

:func:`evaluate_encoder` runs a model over a label source and averages :func:`sample_metrics` over
samples. Static-instance quality clusters the predicted static embeddings of the labelled FOV cells
with k-means (k = the number of true instances there, seeded generator) and scores the clustering with
the adjusted Rand index against the true instances. :func:`embedding_to_rgb` is the 3-component PCA
colouring used to look at embeddings and teacher features.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from creste_lab.encoder.model import CresteEncoder, EncoderOutput
from creste_lab.encoder.targets import EncoderSample, LabelSource, collate

__all__ = ["adjusted_rand_index", "kmeans", "sample_metrics", "evaluate_encoder", "embedding_to_rgb", "predict"]


def adjusted_rand_index(a: np.ndarray, b: np.ndarray) -> float:
    """Adjusted Rand index of two labelings of the same items (Hubert & Arabie 1985).

    Example:
        >>> adjusted_rand_index(np.array([0, 0, 1, 1]), np.array([5, 5, 2, 2]))
        1.0
    """
    a, b = np.asarray(a).ravel(), np.asarray(b).ravel()
    if a.shape != b.shape:
        raise ValueError(f"adjusted_rand_index: shapes differ {a.shape} vs {b.shape}")
    n = a.size
    if n < 2:
        return 1.0
    _, ai = np.unique(a, return_inverse=True)
    _, bi = np.unique(b, return_inverse=True)
    cont = np.zeros((ai.max() + 1, bi.max() + 1), np.int64)
    np.add.at(cont, (ai, bi), 1)
    comb = lambda x: x * (x - 1) / 2.0  # noqa: E731
    s_ij = comb(cont).sum()
    s_a, s_b = comb(cont.sum(1)).sum(), comb(cont.sum(0)).sum()
    expected = s_a * s_b / comb(n)
    max_index = (s_a + s_b) / 2.0
    if max_index == expected:
        return 1.0
    return float((s_ij - expected) / (max_index - expected))


def kmeans(x: Tensor, k: int, generator: torch.Generator, iters: int = 30) -> Tensor:
    """Plain k-means (k-means++ seeding) of (N, E) points; returns (N,) cluster ids."""
    n = x.shape[0]
    k = max(1, min(k, n))
    centres = [x[torch.randint(n, (1,), generator=generator)].squeeze(0)]
    for _ in range(1, k):
        d = torch.cdist(x, torch.stack(centres)).min(1).values ** 2
        p = d / d.sum() if d.sum() > 0 else torch.full_like(d, 1.0 / n)
        centres.append(x[torch.multinomial(p, 1, generator=generator)].squeeze(0))
    c = torch.stack(centres)
    for _ in range(iters):
        assign = torch.cdist(x, c).argmin(1)
        new = torch.stack([x[assign == j].mean(0) if (assign == j).any() else c[j] for j in range(k)])
        if torch.allclose(new, c):
            break
        c = new
    return torch.cdist(x, c).argmin(1)


def embedding_to_rgb(emb: Tensor | np.ndarray) -> np.ndarray:
    """(K, H, W) features → (H, W, 3) uint8 by a 3-component PCA (robust 2–98 % stretch per channel)."""
    e = torch.as_tensor(emb, dtype=torch.float32)
    K, H, W = e.shape
    x = e.reshape(K, -1).t()
    x = x - x.mean(0)
    finite = torch.isfinite(x).all(1)
    x = torch.where(finite[:, None], x, torch.zeros_like(x))
    q = min(3, K)
    _, _, V = torch.pca_lowrank(x, q=q, center=False, niter=4)
    y = (x @ V).numpy()
    lo, hi = np.percentile(y, 2, axis=0), np.percentile(y, 98, axis=0)
    y = np.clip((y - lo) / np.maximum(hi - lo, 1e-9), 0, 1)
    if q < 3:
        y = np.concatenate([y, np.zeros((y.shape[0], 3 - q))], 1)
    return (y.reshape(H, W, 3) * 255).astype(np.uint8)


def predict(model: CresteEncoder, samples: Sequence[EncoderSample]) -> EncoderOutput:
    """Run the model (eval mode, no grad) on samples."""
    b = collate(list(samples))
    model.eval()
    with torch.no_grad():
        return model(b["rgb"], b["depth_m"], b["p2p"], teacher=b["teacher"])


def sample_metrics(out: EncoderOutput, s: EncoderSample, i: int = 0, *, generator: torch.Generator | None = None,
                   depth_range_m: tuple[float, float] | None = None) -> dict[str, float]:  # fmt: skip
    """Metrics of batch element ``i`` of ``out`` against sample ``s`` (NaN where a label is absent).

    ``depth_range_m`` = (near, far) restricts depth AbsRel to labels in that range (the depth bins'
    range, which the network can represent; :func:`evaluate_encoder` passes it); ``None`` = every label > 0.
    ``dynamic_cells`` is the number of true dynamic FOV cells (so a NaN / noisy IoU can be judged),
    ``dynamic_predicted_cells`` the number of FOV cells predicted dynamic (argmax), ``dynamic_hit_cells``
    the cells that are both.
    """
    g = generator or torch.Generator().manual_seed(0)
    m: dict[str, float] = {}
    d_true, d_pred = s.depth_label_m, out.rgbd.depth_m[i]
    valid = d_true > 0
    if depth_range_m is not None:
        valid &= (d_true >= depth_range_m[0]) & (d_true < depth_range_m[1])
    m["depth_absrel"] = float(((d_pred - d_true).abs() / d_true)[valid].mean()) if valid.any() else math.nan
    if out.rgbd.semantic is not None:
        cos = torch.nn.functional.cosine_similarity(out.rgbd.semantic[i], s.teacher, dim=0)
        m["teacher_cosine"] = float(cos[torch.isfinite(cos)].mean())
    else:
        m["teacher_cosine"] = math.nan
    el = s.elevation
    ok = torch.isfinite(el).all(0) & s.fov_mask
    pred = out.bev.elevation[i]
    pred_max = pred[0] + pred[1]
    m["elevation_mae_m"] = float(torch.cat([(pred[0] - el[0])[ok].abs(), (pred_max - el[1])[ok].abs()]).mean()) if ok.any() else math.nan
    lab = s.static_bev
    sel = (lab > 0) & s.fov_mask
    if sel.sum() >= 2:
        emb = torch.nn.functional.normalize(out.bev.static[i].permute(1, 2, 0)[sel], dim=1)
        k = int(torch.unique(lab[sel]).numel())
        m["static_ari"] = adjusted_rand_index(kmeans(emb, k, g).numpy(), lab[sel].numpy())
    else:
        m["static_ari"] = math.nan
    dyn = out.bev.dynamic[i]
    pred_dyn = dyn.argmax(0) > 0 if dyn.shape[0] > 1 else dyn[0] > 0
    t = (s.dynamic_bev > 0) & s.fov_mask
    p = pred_dyn & s.fov_mask
    union = (t | p).sum()
    m["dynamic_iou"] = float((t & p).sum() / union) if t.any() else math.nan
    m["dynamic_cells"] = float(t.sum())
    m["dynamic_predicted_cells"] = float(p.sum())
    m["dynamic_hit_cells"] = float((t & p).sum())
    return m


def evaluate_encoder(model: CresteEncoder, source: LabelSource, keys: Sequence[tuple[str, int]] | None = None, *, batch_size: int = 2,
                     full_depth_range: bool = False) -> dict[str, float]:  # fmt: skip
    """Mean of :func:`sample_metrics` over ``keys`` (NaN-aware; the ``dynamic_*_cells`` counts are summed, ``samples`` counts).

    Depth AbsRel is over labels inside the model's depth-bin range unless ``full_depth_range``.
    Dynamic IoU is the mean over samples that hold at least one true dynamic cell; ``dynamic_iou_pooled``
    is hits / (true ∪ predicted) over the FOV cells of *every* sample (false alarms in frames without a
    mover count too), the steadier number when few cells are dynamic.
    """
    b = model.cfg.rgbd.depth_bins
    rng = None if full_depth_range else (b.min_m, b.max_m)
    keys = list(source.keys() if keys is None else keys)
    rows: list[dict[str, float]] = []
    g = torch.Generator().manual_seed(0)
    for s in range(0, len(keys), batch_size):
        samples = [source.load(*k) for k in keys[s : s + batch_size]]
        out = predict(model, samples)
        rows += [sample_metrics(out, smp, i, generator=g, depth_range_m=rng) for i, smp in enumerate(samples)]
    names = rows[0].keys() if rows else []
    res = {n: float(np.nanmean([r[n] for r in rows])) if any(np.isfinite(r[n]) for r in rows) else math.nan for n in names}
    if rows:
        res["dynamic_cells"] = float(sum(r["dynamic_cells"] for r in rows))
        res["dynamic_predicted_cells"] = float(sum(r["dynamic_predicted_cells"] for r in rows))
        res["dynamic_hit_cells"] = float(sum(r["dynamic_hit_cells"] for r in rows))
        union = res["dynamic_cells"] + res["dynamic_predicted_cells"] - res["dynamic_hit_cells"]
        res["dynamic_iou_pooled"] = res["dynamic_hit_cells"] / union if res["dynamic_cells"] > 0 else math.nan
        res["dynamic_samples"] = float(sum(r["dynamic_cells"] > 0 for r in rows))
    res["samples"] = float(len(rows))
    return res
