"""The streaming runner: a frame source through :class:`~creste_lab.runtime.pipeline.CrestePipeline`, with outputs.

:func:`run_stream` takes frames one at a time from any source (:mod:`creste_lab.runtime.sources`,
:mod:`creste_lab.runtime.bag`), runs the chain, and writes

- ``frames/{sequence}/{frame:06d}.npz`` per frame: ``cost`` (fused with the earlier frames' maps when the pipeline
  has a map memory, ``RuntimeConfig.memory_blend``), ``lethal``, ``reward`` (the frame's own; reward grid),
  ``arc_index`` (−1 when none), ``curvature_m_inv``, ``v_mps``, ``omega_rps``, ``mode``, ``carrot_xy``,
  ``timestamp_s`` — each written atomically (a temp file renamed), so a crash never leaves a partial file;
- ``commands.csv``: one row per processed frame with the command and every stage's latency;
- ``run.mcap`` when asked (JSON messages on ``/creste/command`` and ``/creste/costmap``), streamed into a
  temp file that is renamed only when the run completes;
- ``report.json``: frames processed and skipped (with reasons), frames answered with a stop because the
  model output was not finite (``faults``), latency per stage (mean, median, p90, max, ms) and the frame
  rate (``null``, with ``frame_rate_note``, when no frame was processed); with ``source_stats``, the
  source's own statistics (``source``, e.g. a bag's pairing statistics).

Frames the source could not deliver (:class:`~creste_lab.runtime.sources.Skipped`) and frames the
pipeline refuses (a contract mismatch, a malformed frame) are logged, listed in the report and skipped;
the runner keeps going.

Guidance: with a :class:`PathGuidance` (a recorded or planned path in the world frame) the carrot is
the path point ``carrot_radius_m`` ahead of the robot's closest path point, in the ego frame, and the
current speed comes from consecutive poses; without one the carrot lies straight ahead.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from creste_lab.data.atomic import atomic_save_json, atomic_write, atomic_write_bytes, atomic_write_text
from creste_lab.data.npz import npz_bytes
from creste_lab.polyline import arc_length_m
from creste_lab.runtime.pipeline import STAGES, CrestePipeline, FrameResult
from creste_lab.runtime.sources import Skipped, SourceItem
from creste_lab.types import SensorFrame

__all__ = ["PathGuidance", "RunReport", "run_stream", "latency_summary", "frame_arrays"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PathGuidance:
    """A world-frame path (``(K, 2)`` metres) the carrot follows (e.g. the recorded drive, an OSM route)."""

    xy_m: np.ndarray
    """(K, 2) path vertices, world frame, in driving order."""
    carrot_radius_m: float = 6.0
    """Distance of the carrot ahead of the robot (the paper's 6 m)."""

    def __post_init__(self) -> None:
        xy = np.asarray(self.xy_m, np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2 or not np.isfinite(xy).all():
            raise ValueError(f"PathGuidance.xy_m must be a finite (K >= 2, 2) array, got {xy.shape}")

    def carrot(self, T_world_lidar: np.ndarray) -> tuple[np.ndarray, float]:
        """Ego-frame carrot (2,) and the remaining path length from the robot, metres."""
        xy = np.asarray(self.xy_m, np.float64)
        p = T_world_lidar[:2, 3]
        seg = arc_length_m(xy)
        k = int(np.argmin(np.linalg.norm(xy - p, axis=1)))
        target_s = seg[k] + self.carrot_radius_m
        j = int(np.searchsorted(seg, target_s))
        goal = xy[min(j, len(xy) - 1)]
        R = T_world_lidar[:2, :2]
        ego = R.T @ (goal - p)
        n = float(np.linalg.norm(ego))
        if n > self.carrot_radius_m:
            ego *= self.carrot_radius_m / n
        return ego, float(seg[-1] - seg[k])


@dataclass
class RunReport:
    """What :func:`run_stream` did."""

    out_dir: Path
    processed: int = 0
    skipped: list[dict] = field(default_factory=list)
    faults: list[dict] = field(default_factory=list)
    """Processed frames whose command is a stop (``FrameResult.fault``), with the reason."""
    latency_ms: dict[str, dict[str, float]] = field(default_factory=dict)
    frame_rate_hz: float = float("nan")
    """Frames per second of the chain (NaN when no frame was processed)."""
    files: list[Path] = field(default_factory=list)
    source: dict = field(default_factory=dict)
    """Statistics of the source (``run_stream(source_stats=...)``), e.g. a bag's pairing statistics."""
    precision: dict = field(default_factory=dict)
    """What the chain ran (:meth:`~creste_lab.runtime.precision.PrecisionChoice.to_dict`: requested, chosen, probe times)."""

    def to_dict(self) -> dict:
        """JSON-serialisable summary (a NaN rate is ``null`` with ``frame_rate_note``)."""
        rate = self.frame_rate_hz if math.isfinite(self.frame_rate_hz) else None
        out = {"out_dir": str(self.out_dir), "processed": self.processed, "skipped": self.skipped, "faults": self.faults,
               "latency_ms": self.latency_ms, "frame_rate_hz": rate, "precision": self.precision}  # fmt: skip
        if rate is None:
            out["frame_rate_note"] = "no frame processed (every item was skipped, or the source was empty)"
        if self.source:
            out["source"] = self.source
        return out


def latency_summary(rows: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Mean, median, p90 and max (ms) of each stage and of the total over frames."""
    out: dict[str, dict[str, float]] = {}
    for name in (*STAGES, "total"):
        v = np.array([r[name] for r in rows], np.float64)
        if v.size:
            out[name] = {"mean": float(v.mean()), "median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "max": float(v.max())}
    return out


def frame_arrays(res: FrameResult) -> dict[str, np.ndarray]:
    """The per-frame output arrays written to ``frames/…/*.npz``."""
    c = res.command
    return {
        "cost": res.cost_map.cost.astype(np.float32), "lethal": res.cost_map.lethal, "reward": res.reward,
        "arc_index": np.array(-1 if c.arc_index is None else c.arc_index, np.int32),
        "curvature_m_inv": np.array(c.curvature_m_inv, np.float64), "v_mps": np.array(c.v_mps, np.float64),
        "omega_rps": np.array(c.omega_rps, np.float64), "mode": np.array(c.mode), "carrot_xy": np.asarray(c.carrot_xy, np.float64),
        "timestamp_s": np.array(res.timestamp_s, np.float64),
    }  # fmt: skip


class _McapSink:
    """JSON messages of each frame into an open binary file (MCAP)."""

    def __init__(self, f) -> None:
        from mcap.writer import Writer

        self.w = Writer(f)
        self.w.start(profile="", library="creste_lab")
        schema = self.w.register_schema("creste_lab/Json", "jsonschema", json.dumps({"type": "object"}).encode())
        self.cmd = self.w.register_channel("/creste/command", "json", schema)
        self.cost = self.w.register_channel("/creste/costmap", "json", schema)
        self.n = 0

    def add(self, res: FrameResult) -> None:
        t = int(round(res.timestamp_s * 1e9)) if math.isfinite(res.timestamp_s) else self.n
        c = res.command
        cmd = {"sequence": res.sequence, "frame": res.frame, "v_mps": c.v_mps, "omega_rps": c.omega_rps, "mode": c.mode,
               "arc_index": c.arc_index, "curvature_m_inv": c.curvature_m_inv, "latency_ms": res.latency_ms}  # fmt: skip
        g = res.cost_map.grid
        cost = {"frame": res.frame, "rows": g.rows, "cols": g.cols, "resolution_m": g.resolution_m,
                "cost_u8": np.rint(res.cost_map.cost * 255).astype(np.uint8).ravel().tolist(),
                "lethal": np.flatnonzero(res.cost_map.lethal).tolist()}  # fmt: skip
        self.w.add_message(self.cmd, t, json.dumps(cmd).encode(), t, sequence=self.n)
        self.w.add_message(self.cost, t, json.dumps(cost).encode(), t, sequence=self.n)
        self.n += 1

    def finish(self) -> None:
        self.w.finish()


def run_stream(
    source: Iterable[SourceItem],
    pipeline: CrestePipeline,
    out_dir: str | Path,
    *,
    guidance: PathGuidance | None = None,
    write_frames: bool = True,
    mcap: bool = False,
    progress: bool = True,
    total: int | None = None,
    source_stats: Callable[[], dict] | None = None,
) -> RunReport:
    """Run the chain over a source and write the outputs (module docstring).

    Args:
        source: frames and :class:`Skipped` items, in time order.
        pipeline: the loaded chain.
        out_dir: output folder (created).
        guidance: path the carrot follows (default: straight ahead).
        write_frames: write the per-frame npz files.
        mcap: also write ``run.mcap``.
        progress: a tqdm bar.
        total: number of items, for the bar.
        source_stats: called once the source is exhausted; its dict goes into the report as ``source``.

    Returns:
        The :class:`RunReport` (also written to ``report.json``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rep = RunReport(out, precision=pipeline.precision.to_dict())
    rows: list[dict[str, float]] = []
    csv_rows: list[dict] = []
    prev: SensorFrame | None = None
    pipeline.reset_memory()  # a run starts with an empty map memory

    def skip(item: Skipped | SensorFrame, reason: str) -> None:
        rep.skipped.append({"sequence": item.sequence, "frame": int(item.frame), "reason": reason})
        log.warning("skipped %s/%s: %s", item.sequence, item.frame, reason)

    def loop(sink: _McapSink | None) -> None:
        nonlocal prev
        for item in tqdm(source, total=total, desc="run", disable=not progress or None):
            if isinstance(item, Skipped):
                skip(item, item.reason)
                continue
            carrot, remaining, v_now = None, None, 0.0
            if guidance is not None:
                carrot, remaining = guidance.carrot(item.T_world_lidar)
            if prev is not None and prev.sequence == item.sequence and item.timestamp_s > prev.timestamp_s:
                v_now = float(np.linalg.norm(item.T_world_lidar[:2, 3] - prev.T_world_lidar[:2, 3]) / (item.timestamp_s - prev.timestamp_s))
            try:
                res = pipeline.step(item, carrot, v_now, goal_distance_m=remaining if remaining is not None and remaining < 6.0 else None)
            except ValueError as e:  # ContractError, InputError, malformed frames
                skip(item, f"{type(e).__name__}: {e}")
                continue
            prev = item
            if res.fault is not None:
                rep.faults.append({"sequence": item.sequence, "frame": int(item.frame), "reason": res.fault})
            if write_frames:
                rep.files.append(atomic_write_bytes(out / "frames" / item.sequence / f"{item.frame:06d}.npz", npz_bytes(frame_arrays(res))))
            if sink is not None:
                sink.add(res)
            rows.append({**res.latency_ms, "total": res.total_ms})
            c = res.command
            csv_rows.append({"sequence": item.sequence, "frame": item.frame, "timestamp_s": f"{item.timestamp_s:.6f}", "mode": c.mode,
                             "arc_index": -1 if c.arc_index is None else c.arc_index, "v_mps": f"{c.v_mps:.4f}",
                             "omega_rps": f"{c.omega_rps:.4f}", **{f"{k}_ms": f"{v:.3f}" for k, v in res.latency_ms.items()}})  # fmt: skip
            rep.processed += 1

    if mcap:
        with atomic_write(out / "run.mcap") as f:
            sink = _McapSink(f)
            loop(sink)
            sink.finish()
        rep.files.append(out / "run.mcap")
    else:
        loop(None)
    if source_stats is not None:
        rep.source = source_stats()
    rep.latency_ms = latency_summary(rows)
    if rows:
        rep.frame_rate_hz = 1e3 / rep.latency_ms["total"]["mean"]
    if csv_rows:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(csv_rows[0]))
        w.writeheader()
        w.writerows(csv_rows)
        rep.files.append(atomic_write_text(out / "commands.csv", buf.getvalue()))
    rep.files.append(atomic_save_json(out / "report.json", rep.to_dict()))
    log.info("run: %d frames processed, %d skipped, %.1f Hz", rep.processed, len(rep.skipped), rep.frame_rate_hz)
    return rep
