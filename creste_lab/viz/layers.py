"""BEV layers for the inspector: what the shipped weights make of a frame, each with a legend.

A :class:`BevLayer` is a provider ``frame → (rgb, grid)`` (an image in that frame's ego frame) plus the
HTML legend the inspector shows under its checkbox: a colour bar with units (:func:`colorbar_html`) or a
class legend (:func:`class_legend_html`).

:class:`LearnedMaps` runs the shipped ``lab`` weights (:func:`~creste_lab.runtime.weights.lab_weights`,
loaded with :meth:`~creste_lab.runtime.pipeline.CrestePipeline.from_exports`) on frames of a sequence,
once per frame (a small LRU cache): the encoder's ``y_bev``, then the reward and the cost map exactly as
the deployed chain computes them. :meth:`LearnedMaps.layers` turns one forward pass into five layers:

==========================  ================================================================  ===========
layer                       content                                                           grid
==========================  ================================================================  ===========
encoder features (PCA)      the 32 static ``y_bev`` channels → 3 principal components → RGB   full BEV
predicted elevation         highest predicted surface above the robot's ground, metres        full BEV
dynamic probability         P(dynamic) of the 2-class dynamic head                            full BEV
cost                        ``normalise(−r)`` over the FOV (the planner's input), LiDAR        forward half
                            obstacles marked; transparent outside the FOV
reward                      the MS-FCN reward on the forward half of ``y_bev``; transparent    forward half
                            outside the FOV
==========================  ================================================================  ===========

The PCA basis is fitted on the first frame computed and kept, so a colour means the same feature in
every frame. In the full-grid layers, cells outside the reward's field of view (the FOV trapezoid) are
dimmed: the camera does not see them and nothing downstream reads them; the reward and cost exist only
inside it.
"""

from __future__ import annotations

import functools
import json
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from creste_lab.config import PipelineConfig
from creste_lab.geometry import BevGrid
from creste_lab.viz.mpl import TERRAIN_RGB

if TYPE_CHECKING:  # for annotations only; torch and the reward code are imported on first use
    import torch

    from creste_lab.presets import PresetConfig
    from creste_lab.reward.msfcn import MultiScaleFCN

__all__ = ["BevProvider", "BevLayer", "colorbar_html", "class_legend_html", "colormap_rgb", "FrameMaps", "LearnedMaps",
           "learned_maps_or_reason", "LEARNED_LAYER_NAMES"]  # fmt: skip

log = logging.getLogger(__name__)

BevProvider = Callable[[int], tuple[np.ndarray, BevGrid]]
"""``frame → ((rows, cols, 3 or 4) uint8 image, grid)``: a BEV layer in that frame's ego frame (RGBA: transparent where alpha is 0)."""

LEARNED_LAYER_NAMES = ("encoder features (PCA)", "predicted elevation", "dynamic probability", "cost", "reward")
"""Names of :meth:`LearnedMaps.layers`, bottom to top."""

ELEVATION_RANGE_M = (-0.25, 1.75)
"""Colour range of the predicted-elevation layer, metres above the robot's ground (the splat's z range is
[−2, 1] m in the LiDAR frame, i.e. up to 1.75 m above the ground for the ``lab`` rig)."""

OUTSIDE_FOV_DIM = 0.35
"""Brightness factor of cells outside the FOV in the full-grid layers."""

OUTSIDE_FOV_GREY = 110
"""Grey level of cells outside the FOV in the reward and cost layers (no prediction there)."""

SHIPPED_ROOT = Path(__file__).resolve().parents[1] / "weights" / "lab"
"""The shipped ``lab`` weights (:data:`creste_lab.runtime.weights.WEIGHTS_ROOT` ``/ "lab"``)."""

LETHAL_RGB = (0, 230, 255)
"""Colour of LiDAR-obstacle (lethal) cells in the cost layer."""


@dataclass(frozen=True)
class BevLayer:
    """A BEV layer: an image per frame, and how to read it.

    Calling a layer calls its provider, so a ``BevLayer`` is used wherever a plain provider is.
    """

    provider: BevProvider
    """``frame → (rgb, grid)``."""
    legend: str | Callable[[int], str] = ""
    """HTML shown under the layer's checkbox (colour bar with units, class legend), or ``frame → HTML``."""
    visible: bool = False
    """Ticked when the inspector opens."""
    ready: Callable[[int], bool] | None = None
    """``frame → whether the image is cheap now`` (cached); ``None``: always. The inspector computes a layer
    that is not ready in the background and draws it when done."""

    def __call__(self, frame: int) -> tuple[np.ndarray, BevGrid]:
        """The layer's image of a frame."""
        return self.provider(frame)

    def legend_at(self, frame: int) -> str:
        """The legend HTML for a frame."""
        return self.legend(frame) if callable(self.legend) else self.legend

    def is_ready(self, frame: int) -> bool:
        """Whether :meth:`__call__` is cheap for this frame."""
        return True if self.ready is None else bool(self.ready(frame))


def colormap_rgb(values: np.ndarray, cmap: str, vmin: float, vmax: float) -> np.ndarray:
    """(…) values to (…, 3) uint8 colours of a matplotlib colormap over ``[vmin, vmax]`` (clipped; NaN → grey).

    Example:
        >>> colormap_rgb(np.array([0.0, 1.0]), "gray", 0.0, 1.0).tolist()
        [[0, 0, 0], [255, 255, 255]]
    """
    import matplotlib

    v = np.asarray(values, dtype=np.float64)
    t = np.clip((v - vmin) / max(vmax - vmin, 1e-12), 0.0, 1.0)
    rgb = np.round(matplotlib.colormaps[cmap](np.nan_to_num(t))[..., :3] * 255).astype(np.uint8)
    rgb[~np.isfinite(v)] = OUTSIDE_FOV_GREY
    return rgb


def _hex(rgb) -> str:
    return "#{:02x}{:02x}{:02x}".format(*(int(c) for c in rgb))


def colorbar_html(cmap: str, vmin: float, vmax: float, label: str, *, fmt: str = "{:.2g}", note: str = "",
                  ends: tuple[str, str] | None = None) -> str:  # fmt: skip
    """A horizontal colour bar (CSS gradient of ``cmap``) with its end values (or ``ends``), a label with units and a note.

    Example:
        >>> "linear-gradient" in colorbar_html("viridis", 0, 1, "P(dynamic)")
        True
    """
    stops = colormap_rgb(np.linspace(0.0, 1.0, 9), cmap, 0.0, 1.0)
    grad = ", ".join(_hex(c) for c in stops)
    lo, hi = ends if ends is not None else (fmt.format(vmin), fmt.format(vmax))
    extra = f'<div style="opacity:0.75">{note}</div>' if note else ""
    return (f'<div style="font-size:0.78em;line-height:1.25;margin:0 0 6px 0">'
            f'<div>{label}</div>'
            f'<div style="height:10px;border-radius:2px;background:linear-gradient(to right, {grad})"></div>'
            f'<div style="display:flex;justify-content:space-between"><span>{lo}</span><span>{hi}</span></div>'
            f"{extra}</div>")  # fmt: skip


def class_legend_html(classes, *, note: str = "") -> str:
    """A swatch and the name of each terrain class id in ``classes`` (display colours of :data:`TERRAIN_RGB`).

    Example:
        >>> "grass" in class_legend_html([5])
        True
    """
    from creste_lab.sim.scene import Terrain

    items = []
    for c in sorted({int(c) for c in classes}):
        if c not in TERRAIN_RGB:
            continue
        t = Terrain(c)
        items.append(f'<span style="white-space:nowrap;margin-right:8px"><span style="display:inline-block;width:10px;'
                     f'height:10px;background:{_hex(TERRAIN_RGB[t])};border:1px solid #0003;margin-right:3px"></span>'
                     f"{t.name.lower().replace('_', ' ')}</span>")  # fmt: skip
    extra = f'<div style="opacity:0.75">{note}</div>' if note else ""
    return f'<div style="font-size:0.78em;line-height:1.5;margin:0 0 6px 0">{" ".join(items)}{extra}</div>'


@dataclass(frozen=True, eq=False)
class FrameMaps:
    """What the shipped weights predict for one frame (ego frame of that frame)."""

    frame: int
    """Frame index."""
    features_rgb: np.ndarray
    """(rows, cols, 3) uint8 PCA colours of the static ``y_bev`` channels on the full BEV grid."""
    elevation_m: np.ndarray
    """(rows, cols) float32 highest predicted surface above the robot's ground, metres (full BEV grid)."""
    dynamic_prob: np.ndarray
    """(rows, cols) float32 P(dynamic) in [0, 1] (full BEV grid; NaN for a head without class logits)."""
    reward: np.ndarray
    """(Hr, Wr) float32 reward on the reward grid (forward half)."""
    cost: np.ndarray
    """(Hr, Wr) float32 cost in [0, 1] on the reward grid (1 outside the FOV)."""
    lethal: np.ndarray
    """(Hr, Wr) bool LiDAR obstacle cells on the reward grid."""
    reward_input: torch.Tensor
    """(C, Hr, Wr) float32 torch tensor: the reward network's input (to retrain on)."""
    seconds: float
    """Wall time of the computation (encoder, reward, cost, images)."""


class LearnedMaps:
    """The shipped encoder and reward run on frames of one sequence, once per frame.

    Args:
        dataset: a :class:`~creste_lab.data.coda.CodaDataset`.
        sequence: the sequence.
        encoder_dir: encoder export (default: the shipped ``lab`` encoder).
        reward_dir: reward checkpoint trained on that encoder (default: the shipped ``lab`` reward).
        cache_frames: frames kept (about 1.3 MB each).

    Raises:
        FileNotFoundError, ValueError: the weights are missing or modified (from ``lab_weights``).
    """

    def __init__(self, dataset, sequence: str, *, encoder_dir: str | Path | None = None, reward_dir: str | Path | None = None,
                 cache_frames: int = 32) -> None:  # fmt: skip
        self.dataset, self.sequence = dataset, sequence
        # The shipped parts are located here without importing creste_lab.runtime (which imports torch, ~3 s), so
        # the viewer opens at once; their digests are checked by lab_weights() when the pipeline is first loaded.
        self._shipped = tuple(p for p, d in (("encoder", encoder_dir), ("reward", reward_dir)) if d is None)
        self.encoder_dir = Path(encoder_dir) if encoder_dir is not None else SHIPPED_ROOT / "encoder"
        self.reward_dir = Path(reward_dir) if reward_dir is not None else SHIPPED_ROOT / "reward"
        for f in (self.encoder_dir / "contract.json", self.reward_dir / "reward.json"):
            if not f.is_file():
                hint = " (make the shipped ones with `creste-lab train-runtime-weights`)" if self._shipped else ""
                raise FileNotFoundError(f"no weights: {f} not found{hint}")
        rec = json.loads((self.encoder_dir / "contract.json").read_text())
        self._bev = PipelineConfig.from_dict(rec["pipeline"]).bev
        self.preset: str = rec["pipeline"].get("name", "?")
        """The pipeline preset the encoder was exported for."""
        self.cache_frames = cache_frames
        self._pipe = None
        self._cache: OrderedDict[int, FrameMaps] = OrderedDict()
        self._lock = threading.RLock()
        self._pca: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def pipeline(self):
        """The :class:`~creste_lab.runtime.pipeline.CrestePipeline` (loaded on first use)."""
        with self._lock:
            if self._pipe is None:
                from creste_lab.runtime.pipeline import CrestePipeline, RuntimeConfig
                from creste_lab.runtime.weights import lab_weights

                t0 = time.perf_counter()
                for part in self._shipped:
                    lab_weights(part)  # refuses a modified or partial copy of the shipped weights
                # fp32 eager: the layers show the model's own numbers, and no precision probe delays the first frame
                self._pipe = CrestePipeline.from_exports(self.encoder_dir, self.reward_dir, RuntimeConfig(precision="fp32"))
                log.info("learned layers: loaded %s and %s in %.2f s", self.encoder_dir, self.reward_dir, time.perf_counter() - t0)
            return self._pipe

    def cached(self, frame: int) -> bool:
        """Whether a frame's maps are computed."""
        return frame in self._cache

    def maps(self, frame: int) -> FrameMaps:
        """A frame's maps (computed on first request, then cached).

        Raises:
            ContractError: the frame does not fit the encoder's input contract.
        """
        with self._lock:
            if frame in self._cache:
                self._cache.move_to_end(frame)
                return self._cache[frame]
            m = self._compute(frame)
            self._cache[frame] = m
            while len(self._cache) > self.cache_frames:
                self._cache.popitem(last=False)
            return m

    def reward_model(self) -> MultiScaleFCN:
        """A fresh copy of the reward network (to fine-tune without touching the one in use)."""
        from creste_lab.reward.train import load_checkpoint

        return load_checkpoint(self.reward_dir)

    def _compute(self, frame: int) -> FrameMaps:
        import torch

        from creste_lab.reward.bev_inputs import reward_input_from_bev

        t0 = time.perf_counter()
        pipe = self.pipeline
        f = self.dataset.frame(self.sequence, frame)
        y = pipe.perceive(*pipe.preprocess(f))
        r = pipe.reward(y)
        cm = pipe.cost(r, f)
        enc = pipe.encoder.cfg.bev
        y0 = y[0].cpu()
        static = y0[: enc.static_dim].numpy()
        if enc.dynamic_loss == "ce" and enc.dynamic_classes == 2:
            p_dyn = torch.softmax(y0[enc.static_dim : enc.static_dim + 2], 0)[1].numpy()
        else:  # a SupCon dynamic head outputs an embedding, not class logits: no probability to show
            p_dyn = np.full(y0.shape[-2:], np.nan, np.float32)
        elev_min, elev_h = y0[-2].numpy(), y0[-1].numpy()
        top_m = elev_min + np.maximum(elev_h, 0.0) + pipe.pipeline.rig.lidar_height_m
        m = FrameMaps(frame, self._pca_rgb(static), top_m.astype(np.float32), p_dyn.astype(np.float32), r.astype(np.float32),
                      cm.cost.astype(np.float32), cm.lethal.copy(), reward_input_from_bev(y, pipe.spec)[0].cpu(),
                      time.perf_counter() - t0)  # fmt: skip
        log.info("learned layers: frame %d in %.2f s", frame, m.seconds)
        return m

    def _pca_rgb(self, static: np.ndarray) -> np.ndarray:
        """(K, rows, cols) → (rows, cols, 3) uint8 with the basis and stretch of the first frame seen."""
        K, H, W = static.shape
        x = np.nan_to_num(static.reshape(K, -1).T.astype(np.float64))
        if self._pca is None:
            fit = x[self.full_fov.reshape(-1)] if self.full_fov.any() else x
            mean = fit.mean(0)
            _, _, vt = np.linalg.svd(fit - mean, full_matrices=False)
            basis = vt[:3].T
            y = (fit - mean) @ basis
            self._pca = (mean, basis, np.percentile(y, 2, axis=0), np.percentile(y, 98, axis=0))
        mean, basis, lo, hi = self._pca
        y = np.clip(((x - mean) @ basis - lo) / np.maximum(hi - lo, 1e-9), 0.0, 1.0)
        if y.shape[1] < 3:
            y = np.concatenate([y, np.zeros((len(y), 3 - y.shape[1]))], 1)
        return (y.reshape(H, W, 3) * 255).astype(np.uint8)

    # ---- the five layers --------------------------------------------------------------------

    @property
    def bev_grid(self) -> BevGrid:
        """The full BEV grid of the encoder's contract."""
        b = self._bev
        return b.grid

    @property
    def reward_grid(self) -> BevGrid:
        """The reward grid (forward half of the BEV)."""
        from creste_lab.reward.config import reward_grid

        return reward_grid(self._bev).grid

    @functools.cached_property
    def full_fov(self) -> np.ndarray:
        """(rows, cols) FOV trapezoid on the full BEV grid."""
        b = self._bev
        return b.grid.fov_mask(b.fov_deg, b.fov_near_m, b.fov_far_m)

    @functools.cached_property
    def reward_fov(self) -> np.ndarray:
        """(Hr, Wr) FOV trapezoid on the reward grid."""
        from creste_lab.reward.config import reward_grid

        return reward_grid(self._bev).fov_mask()

    def _dim_outside(self, rgb: np.ndarray) -> np.ndarray:
        out = rgb.copy()
        out[~self.full_fov] = (out[~self.full_fov] * OUTSIDE_FOV_DIM).astype(np.uint8)
        return out

    def features_rgb(self, frame: int) -> np.ndarray:
        """Encoder features (PCA → RGB), dimmed outside the FOV."""
        return self._dim_outside(self.maps(frame).features_rgb)

    def elevation_rgb(self, frame: int) -> np.ndarray:
        """Predicted elevation (turbo over :data:`ELEVATION_RANGE_M`), dimmed outside the FOV."""
        return self._dim_outside(colormap_rgb(self.maps(frame).elevation_m, "turbo", *ELEVATION_RANGE_M))

    def dynamic_rgb(self, frame: int) -> np.ndarray:
        """P(dynamic) (inferno over [0, 1]), dimmed outside the FOV."""
        return self._dim_outside(colormap_rgb(self.maps(frame).dynamic_prob, "inferno", 0.0, 1.0))

    def reward_rgb(self, frame: int) -> np.ndarray:
        """(Hr, Wr, 4) the reward (viridis over :meth:`reward_range`), transparent outside the FOV."""
        lo, hi = self.reward_range(frame)
        return _with_alpha(colormap_rgb(self.maps(frame).reward, "viridis", lo, hi), self.reward_fov)

    def reward_range(self, frame: int) -> tuple[float, float]:
        """Colour range of a frame's reward: its minimum and 98th percentile over the FOV (a few peaks would
        otherwise leave the rest of the map in the bottom colour)."""
        r = self.maps(frame).reward[self.reward_fov]
        r = r[np.isfinite(r)]
        if not r.size:
            return 0.0, 1.0
        lo, hi = float(r.min()), float(np.percentile(r, 98))
        return lo, hi if hi > lo else lo + 1e-6

    def cost_rgb(self, frame: int) -> np.ndarray:
        """(Hr, Wr, 4) the cost map (magma over [0, 1]; LiDAR obstacles in :data:`LETHAL_RGB`), transparent outside the FOV."""
        m = self.maps(frame)
        rgb = colormap_rgb(m.cost, "magma", 0.0, 1.0)
        rgb[m.lethal] = LETHAL_RGB
        return _with_alpha(rgb, self.reward_fov | m.lethal)

    def layers(self, *, visible: tuple[str, ...] = ("reward",)) -> dict[str, BevLayer]:
        """The five :data:`LEARNED_LAYER_NAMES` layers, bottom to top, with their legends."""
        g, gr = self.bev_grid, self.reward_grid
        fov_note = "dimmed: outside the field of view the reward reads"
        b = self._bev

        def reward_legend(frame: int) -> str:
            if not self.cached(frame):
                return colorbar_html("viridis", 0, 1, "reward (a.u.): computing …")
            lo, hi = self.reward_range(frame)
            return colorbar_html("viridis", lo, hi, "reward r(s), a.u. (higher = preferred); this frame's min to 98th percentile", fmt="{:.2f}",
                                 note=f"shown only inside the {b.fov_deg:.0f}° FOV the reward is trained on")  # fmt: skip

        specs: dict[str, tuple[Callable[[int], np.ndarray], BevGrid, str | Callable[[int], str]]] = {
            "encoder features (PCA)": (self.features_rgb, g,
                '<div style="font-size:0.78em;margin:0 0 6px 0">the 32 static channels of the encoder\'s y<sub>BEV</sub> '
                f"projected on their 3 principal components → R, G, B: similar colour = similar learned feature. {fov_note}.</div>"),
            "predicted elevation": (self.elevation_rgb, g, colorbar_html("turbo", *ELEVATION_RANGE_M,
                "highest predicted surface above the robot's ground, m", fmt="{:.2f}", note=fov_note)),
            "dynamic probability": (self.dynamic_rgb, g, colorbar_html("inferno", 0.0, 1.0,
                "P(dynamic: pedestrian or car) from the dynamic head", note=fov_note)),
            "cost": (self.cost_rgb, gr, colorbar_html("magma", 0.0, 1.0, "planner cost = normalised −reward (per metre driven)",
                note=f'<span style="color:{_hex(LETHAL_RGB)}">■</span> LiDAR obstacle (lethal); outside the FOV (not shown) the cost is 1')),
            "reward": (self.reward_rgb, gr, reward_legend),
        }  # fmt: skip
        return {name: BevLayer(_on_grid(fn, grid), legend, name in visible, self.cached)
                for name, (fn, grid, legend) in specs.items()}  # fmt: skip


def _on_grid(image: Callable[[int], np.ndarray], grid: BevGrid) -> BevProvider:
    """A provider ``frame → (image(frame), grid)``."""
    return lambda frame: (image(frame), grid)


def _with_alpha(rgb: np.ndarray, opaque: np.ndarray) -> np.ndarray:
    """(H, W, 3) → (H, W, 4) uint8, transparent where ``opaque`` is False."""
    return np.concatenate([rgb, np.where(opaque, 255, 0).astype(np.uint8)[..., None]], -1)


def learned_maps_or_reason(dataset, sequence: str, preset: str | PresetConfig, *, encoder_dir: str | Path | None = None,
                           reward_dir: str | Path | None = None) -> tuple[LearnedMaps | None, str]:  # fmt: skip
    """:class:`LearnedMaps` for a sequence, or ``(None, why not)`` (weights missing or modified, another preset).

    ``preset`` is the sequence's preset: its name or its :class:`~creste_lab.presets.PresetConfig` (only the name is
    compared with the one the encoder export records).
    """
    name = preset if isinstance(preset, str) else preset.name
    try:
        lm = LearnedMaps(dataset, sequence, encoder_dir=encoder_dir, reward_dir=reward_dir)
        if lm.preset != name:
            return None, f"the weights are for the {lm.preset!r} preset and this sequence is {name!r}"
        return lm, ""
    except (FileNotFoundError, ValueError, KeyError) as e:
        return None, str(e)
