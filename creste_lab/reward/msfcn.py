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

An optional :class:`InputAdapter` in front (``channels=`` and ``frame_norm_mask=``) makes the network read a subset of
its input's channels, each standardised per frame over the FOV cells (a departure used by the runtime reward on the
encoder's ``y_bev``; ``docs/reward.md`` §7). It lives inside the network, so every reader of a checkpoint feeds the same
full input and gets the same transform.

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

__all__ = ["ConvLayer", "KERNELS", "InputAdapter", "MultiScaleFCN"]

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


class InputAdapter(nn.Module):
    """What a reward network reads of its input: some of the channels, each optionally standardised per frame.

    Standardising a channel over the FOV cells of each frame (mean 0, standard deviation 1) removes what a whole frame
    shares — a lighting or exposure shift that moves every cell's feature alike — and keeps how cells differ within
    the frame, which is all a plan reads. Cells outside the mask are shifted and scaled by the same frame statistics.
    A channel whose standard deviation over the mask is at most :attr:`MIN_STD` (constant there) becomes 0 everywhere,
    so the output is exactly invariant to any per-frame affine change ``a·x + b`` (a > 0) of a channel.

    Example:
        >>> a = InputAdapter(3, channels=(0, 2), frame_norm_mask=torch.ones(2, 2, dtype=torch.bool))
        >>> x = torch.arange(12.0).reshape(1, 3, 2, 2)
        >>> torch.allclose(a(x), a(3 * x + 1))   # a per-frame affine change of a channel changes nothing
        True
        >>> a(x).shape
        torch.Size([1, 2, 2, 2])
    """

    MIN_STD: float = 1e-3
    """Standard deviation over the mask at or below which a channel counts as constant in the frame."""
    index: Tensor
    """(K,) long: the input channels read, in order (a buffer, saved with the weights)."""
    mask: Tensor
    """(H, W) bool cells of the per-frame statistics, or an empty (0, 0) tensor for none (a buffer)."""

    def __init__(self, in_channels: int, channels: tuple[int, ...] | None = None, frame_norm_mask: Tensor | None = None) -> None:
        """Build the adapter.

        Args:
            in_channels: channels of the full input.
            channels: the input channels read, in order (None: all).
            frame_norm_mask: (H, W) bool cells whose per-frame statistics standardise each channel (None: no
                standardisation).
        """
        super().__init__()
        idx = tuple(range(in_channels)) if channels is None else tuple(int(c) for c in channels)
        if not idx or min(idx) < 0 or max(idx) >= in_channels or len(set(idx)) != len(idx):
            raise ValueError(f"InputAdapter: channels must be distinct indices in [0, {in_channels}), got {channels}")
        if frame_norm_mask is not None and (frame_norm_mask.ndim != 2 or frame_norm_mask.dtype != torch.bool
                                            or not bool(frame_norm_mask.any())):  # fmt: skip
            raise ValueError("InputAdapter: frame_norm_mask must be a non-empty (H, W) bool mask")
        self.in_channels = in_channels
        self.reads_all = idx == tuple(range(in_channels))
        self.register_buffer("index", torch.tensor(idx, dtype=torch.long))
        self.register_buffer("mask", frame_norm_mask.clone() if frame_norm_mask is not None else torch.zeros(0, 0, dtype=torch.bool))

    def record(self) -> dict:
        """What a checkpoint records to rebuild the adapter (the mask itself is a buffer of the state dict)."""
        return {"channels": self.index.tolist(), "frame_norm_shape": list(self.mask.shape) if self.frame_norm else None}

    @property
    def out_channels(self) -> int:
        """Channels the network behind reads."""
        return int(self.index.numel())

    @property
    def frame_norm(self) -> bool:
        """Whether channels are standardised per frame."""
        return self.mask.numel() > 0

    def forward(self, x: Tensor) -> Tensor:
        """(B, in_channels, H, W) → (B, out_channels, H, W)."""
        if not self.reads_all:
            x = x.index_select(1, self.index)
        if not self.frame_norm:
            return x
        if tuple(x.shape[-2:]) != tuple(self.mask.shape):
            raise ValueError(f"InputAdapter: input cells {tuple(x.shape[-2:])} do not match the mask {tuple(self.mask.shape)}")
        v = x[:, :, self.mask].float()
        mu, sd = v.mean(-1)[..., None, None], v.std(-1)[..., None, None]
        flat = sd <= self.MIN_STD  # a channel constant over the frame's mask says nothing there: 0 everywhere
        z = torch.where(flat, 0.0, (x.float() - mu) / torch.where(flat, 1.0, sd))
        return z.to(x.dtype)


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

    def __init__(self, in_channels: int, config: MsfcnConfig | None = None, *, channels: tuple[int, ...] | None = None,
                 frame_norm_mask: Tensor | None = None) -> None:  # fmt: skip
        """Build the network.

        Args:
            in_channels: C, channels of the structured BEV input.
            config: widths, output head, norm and kernels (:data:`KERNELS`); None uses the paper's table.
            channels: read only these input channels (an :class:`InputAdapter`; None: all).
            frame_norm_mask: (H, W) bool cells over which each read channel is standardised per frame (None: none).
        """
        super().__init__()
        if in_channels < 1:
            raise ValueError(f"MultiScaleFCN: in_channels must be >= 1, got {in_channels}")
        cfg = config or MsfcnConfig()
        k5, k3 = KERNELS[cfg.kernels]
        self.in_channels = in_channels
        self.config = cfg
        self.adapter: InputAdapter | None = None if channels is None and frame_norm_mask is None else InputAdapter(in_channels, channels, frame_norm_mask)
        c_read = in_channels if self.adapter is None else self.adapter.out_channels
        p0, p1 = cfg.prepool
        s0, s1 = cfg.skip
        t0, t1 = cfg.trunk
        n = cfg.norm
        bias = n == "none"
        self.prepool = nn.Sequential(ConvLayer(c_read, p0, k5, n), ConvLayer(p0, p1, k3, n))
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
        h = self.prepool(x if self.adapter is None else self.adapter(x))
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
