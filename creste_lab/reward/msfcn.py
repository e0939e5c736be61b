"""The multi-scale FCN reward r_φ of CREStE (paper's architecture table; reference §4.2).

Input: the structured BEV map, pooled and cropped to the reward grid, ``(B, C, H, W)`` (C = 40 for
the encoder's ``[static 32 | dynamic 6 | elevation 2]``, C = 17 for the world's ground truth, see
:mod:`creste_lab.reward.bev_inputs`). Output: one reward per cell, ``(B, H, W)``.

Layout (a *ConvLayer* is conv (padding k//2, no bias) → BN → ReLU; all convs Xavier-uniform)::

    prepool   ConvLayer C→p0 k5, ConvLayer p0→p1 k3                         h      @ H×W
    skip(h)   ConvLayer p1→s0 k3, ConvLayer s0→s1 k1                         s1 ch  @ H×W
    trunk(h)  MaxPool 2 → conv p1→t0 k3, ReLU, BN, ReLU → conv t0→t1 k1, ReLU, BN, ReLU
              → bilinear ×2                                                  t1 ch  @ H×W
    postpool  concat(trunk, skip) → conv (t1+s1)→1 k1 → BN → ReLU (or no ReLU)  r   @ H×W

``MsfcnConfig.norm`` replaces every BatchNorm by GroupNorm (``"group"``) or drops it (``"none"``, the
convolutions then carry biases); without BatchNorm the head is a plain 1×1 convolution with a bias,
so the reward's scale is learned rather than re-standardised per batch.

``MsfcnConfig(kernels="1x1")`` (default ``"paper"``) makes every convolution 1×1 while keeping the layout: each cell's prepool and skip features then read that cell only, and the trunk still sees the 2×2-pooled
map (max pool, bilinear ×2), so the receptive field shrinks from ≥ 7×7 to the trunk's ≈ 4×4 footprint.

The paper preset uses the reference widths ``p = (64, 32)``, ``s = (32, 16)``, ``t = (32, 32)``;
the ``lab`` preset halves them. The reference's "ReLU, then BN, ReLU" order in the trunk is kept.
The reward has no action dependence.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from creste_lab.geometry import BevGrid
from creste_lab.reward.config import MsfcnConfig

__all__ = ["ConvLayer", "KERNELS", "MultiScaleFCN"]

KERNELS: dict[str, tuple[int, int]] = {"paper": (5, 3), "1x1": (1, 1)}
"""Kernel sets of :class:`MultiScaleFCN`: (first prepool conv, the other spatial convs); the 1×1 convs stay 1×1."""


def _norm(kind: str, channels: int) -> nn.Module:
    """The normalisation layer of ``MsfcnConfig.norm`` (identity for ``"none"``)."""
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        return nn.GroupNorm(_groups(channels), channels)
    return nn.Identity()


def _groups(channels: int) -> int:
    """Largest group count ≤ 8 that divides ``channels`` (GroupNorm)."""
    return next(g for g in (8, 4, 2, 1) if channels % g == 0)


class ConvLayer(nn.Sequential):
    """conv (padding k//2) → norm → ReLU; the conv has a bias only when there is no normalisation."""

    def __init__(self, c_in: int, c_out: int, kernel: int, norm: str = "batch") -> None:
        super().__init__(
            nn.Conv2d(c_in, c_out, kernel, padding=kernel // 2, bias=norm == "none"), _norm(norm, c_out),
            nn.ReLU(inplace=True),
        )  # fmt: skip


class MultiScaleFCN(nn.Module):
    """r_φ: structured BEV (B, C, H, W) → per-cell reward (B, H, W); H and W must be even.

    Example:
        >>> net = MultiScaleFCN(17, MsfcnConfig(prepool=(8, 8), skip=(8, 4), trunk=(8, 8)))
        >>> net(torch.zeros(2, 17, 8, 16)).shape
        torch.Size([2, 8, 16])
    """

    # Declared, not set here: a fresh network has neither (readers use ``getattr(model, name, None)``).
    cost_calibration: tuple[float, float] | None
    """Fixed reward range of :func:`~creste_lab.reward.train.calibrate_cost` (set by training and
    :func:`~creste_lab.reward.train.load_checkpoint`)."""
    grid: BevGrid | None
    """The reward grid the network was trained on (set by training and ``load_checkpoint``)."""

    def __init__(self, in_channels: int, config: MsfcnConfig | None = None) -> None:
        """Build the network.

        Args:
            in_channels: C, channels of the structured BEV input.
            config: widths, output head, norm and kernels (:data:`KERNELS`); None uses the paper's table.
        """
        super().__init__()
        if in_channels < 1:
            raise ValueError(f"MultiScaleFCN: in_channels must be >= 1, got {in_channels}")
        cfg = config or MsfcnConfig()
        k5, k3 = KERNELS[cfg.kernels]
        self.in_channels = in_channels
        self.config = cfg
        p0, p1 = cfg.prepool
        s0, s1 = cfg.skip
        t0, t1 = cfg.trunk
        n = cfg.norm
        bias = n == "none"
        self.prepool = nn.Sequential(ConvLayer(in_channels, p0, k5, n), ConvLayer(p0, p1, k3, n))
        self.skip = nn.Sequential(ConvLayer(p1, s0, k3, n), ConvLayer(s0, s1, 1, n))
        self.trunk = nn.Sequential(
            nn.MaxPool2d(2),
            nn.Conv2d(p1, t0, k3, padding=k3 // 2, bias=bias), nn.ReLU(), _norm(n, t0), nn.ReLU(),
            nn.Conv2d(t0, t1, 1, bias=bias), nn.ReLU(), _norm(n, t1), nn.ReLU(),
        )  # fmt: skip
        if n == "batch":  # the reference: BN on the one-channel reward itself
            self.head = nn.Sequential(nn.Conv2d(t1 + s1, 1, 1, bias=False), nn.BatchNorm2d(1))
        else:
            self.head = nn.Sequential(nn.Conv2d(t1 + s1, 1, 1, bias=True))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Xavier-uniform convolutions, zero biases, unit/zero norms (a fresh reward, as Phase III wants)."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
                m.reset_parameters()

    def features(self, x: Tensor) -> Tensor:
        """The 48-channel (t1 + s1) multi-scale feature map before the output head, (B, t1+s1, H, W)."""
        h = self.prepool(x)
        t = F.interpolate(self.trunk(h), size=h.shape[-2:], mode="bilinear", align_corners=False)
        return torch.cat([t, self.skip(h)], dim=1)

    def forward(self, x: Tensor) -> Tensor:
        """Per-cell reward.

        Args:
            x: (B, C, H, W) structured BEV on the reward grid, H and W even.

        Returns:
            (B, H, W) reward (≥ 0 with the ``"relu"`` head).

        Raises:
            ValueError: on a wrong channel count or odd spatial size.
        """
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"MultiScaleFCN: expected (B, {self.in_channels}, H, W), got {tuple(x.shape)}")
        if x.shape[-1] % 2 or x.shape[-2] % 2:
            raise ValueError(f"MultiScaleFCN: H and W must be even (2× pooled trunk), got {tuple(x.shape[-2:])}")
        r = self.head(self.features(x))[:, 0]
        return F.relu(r) if self.config.output == "relu" else r
