"""The PCA basis of teacher features: fitted on a token sample, saved, and projected to targets and RGB previews.

Departure from the reference (reference §2.3), deliberate: the basis is **saved** (mean + components, safetensors)
and the mean **is subtracted** before projecting; the reference neither saves the basis nor centres the projection.
Components are the exact top right-singular vectors of the centred sample (``numpy.linalg.svd`` in float64), with a
sign fixed so that each component's largest-magnitude loading is positive (reproducible across runs).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from creste_lab.data.atomic import atomic_write_bytes
from creste_lab.labels.teacher_weights import CorruptCacheError

__all__ = ["PcaBasis", "fit_pca", "pca_to_rgb"]


@dataclass(frozen=True)
class PcaBasis:
    """A saved PCA projection of teacher features."""

    mean: np.ndarray
    """(C,) float32 mean of the fitting sample."""
    components: np.ndarray
    """(K, C) float32 orthonormal principal directions, strongest first."""
    explained_variance: np.ndarray
    """(K,) float32 variance of the sample along each component."""

    def __post_init__(self) -> None:
        if (
            self.components.ndim != 2
            or self.mean.shape != (self.components.shape[1],)
            or self.explained_variance.shape != (self.components.shape[0],)
        ):
            raise ValueError(
                "PcaBasis: need mean (C,), components (K, C), explained_variance (K,), "
                f"got {self.mean.shape}, {self.components.shape}, {self.explained_variance.shape}"
            )

    @property
    def n_components(self) -> int:
        """K."""
        return int(self.components.shape[0])

    def project(self, features: np.ndarray) -> np.ndarray:
        """(..., C) features → (..., K) coordinates ``(f − mean) · componentsᵀ``."""
        f = np.asarray(features, dtype=np.float32)
        if f.shape[-1] != self.mean.shape[0]:
            raise ValueError(f"PcaBasis.project: features have {f.shape[-1]} channels, the basis {self.mean.shape[0]}")
        return (f - self.mean) @ self.components.T

    def target(self, features_hwc: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
        """(h, w, C) patch features → (K, H, W) float32 PCA target, bilinearly resized (as the reference)."""
        import cv2

        z = self.project(features_hwc).astype(np.float32)
        H, W = out_hw
        out = np.empty((self.n_components, H, W), np.float32)
        for c0 in range(0, self.n_components, 256):  # cv2 handles at most 512 channels
            sl = slice(c0, min(c0 + 256, self.n_components))
            r = cv2.resize(z[..., sl], (W, H), interpolation=cv2.INTER_LINEAR)
            out[sl] = r.reshape(H, W, -1).transpose(2, 0, 1)
        return out

    def to_bytes(self) -> bytes:
        """Serialise as safetensors (``mean``, ``components``, ``explained_variance``)."""
        from safetensors.numpy import save

        return save(
            {"mean": self.mean, "components": self.components, "explained_variance": self.explained_variance},
            metadata={"format": "creste_lab.PcaBasis/1"},
        )

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write atomically as safetensors."""
        return atomic_write_bytes(path, self.to_bytes())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> PcaBasis:
        """Read a basis written by :meth:`save`.

        Raises:
            FileNotFoundError / CorruptCacheError: missing or unreadable file.
        """
        from safetensors.numpy import load_file

        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"PCA basis not found: {p}")
        try:
            d = load_file(str(p))
            return cls(d["mean"], d["components"], d["explained_variance"])
        except (KeyError, ValueError, OSError, Exception) as e:
            raise CorruptCacheError(f"{p}: not a readable PCA basis ({e})") from e


def fit_pca(
    feature_grids: list[np.ndarray],
    n_components: int,
    rng: np.random.Generator,
    *,
    tokens_per_image: int = 100,
    max_tokens: int = 100_000,
) -> PcaBasis:
    """Fit a PCA basis on a random sample of patch tokens (the reference: 100 tokens per image, ≤ 100 000).

    Args:
        feature_grids: per-image (h, w, C) or (N, C) teacher features.
        n_components: K (≤ C and ≤ the number of sampled tokens).
        rng: the random generator that picks the tokens.
        tokens_per_image: tokens sampled from each image (all of them if fewer).
        max_tokens: cap on the total sample.

    Returns:
        :class:`PcaBasis` with the sample mean and the top-K right singular vectors.
    """
    if not feature_grids:
        raise ValueError("fit_pca: need at least one feature grid")
    rows = []
    for f in feature_grids:
        x = np.asarray(f, dtype=np.float32).reshape(-1, np.asarray(f).shape[-1])
        take = rng.choice(len(x), size=min(tokens_per_image, len(x)), replace=False)
        rows.append(x[np.sort(take)])
    X = np.concatenate(rows)
    if len(X) > max_tokens:
        X = X[np.sort(rng.choice(len(X), size=max_tokens, replace=False))]
    C = X.shape[1]
    if not 1 <= n_components <= min(C, len(X)):
        raise ValueError(f"fit_pca: n_components must be in 1..{min(C, len(X))}, got {n_components}")
    mean = X.mean(0, dtype=np.float64)
    Xc = (X - mean).astype(np.float64)
    _, s, Vt = np.linalg.svd(Xc, full_matrices=False)
    V = Vt[:n_components]
    sign = np.sign(V[np.arange(n_components), np.abs(V).argmax(1)])
    V = V * sign[:, None]
    var = (s[:n_components] ** 2) / max(len(X) - 1, 1)
    return PcaBasis(mean.astype(np.float32), V.astype(np.float32), var.astype(np.float32))


def pca_to_rgb(target_khw: np.ndarray) -> np.ndarray:
    """First three PCA channels (K, H, W) → (H, W, 3) uint8, robustly scaled (median ± 2·MAD, as the reference)."""
    z = np.asarray(target_khw, dtype=np.float32)[:3]
    if z.shape[0] < 3:
        z = np.concatenate([z, np.zeros((3 - z.shape[0],) + z.shape[1:], np.float32)])
    out = np.empty(z.shape[1:] + (3,), np.uint8)
    for c in range(3):
        med = np.median(z[c])
        mad = np.median(np.abs(z[c] - med)) + 1e-6
        out[..., c] = (np.clip((z[c] - med) / (4 * mad) + 0.5, 0, 1) * 255).astype(np.uint8)
    return out
