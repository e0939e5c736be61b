"""Headless deployment: frame sources (CODa folder, ROS bags; the embedded world's live frames are
``live_frames`` of the simulator's ``generate`` module), the input-contract
check, the per-frame chain (exported encoder → reward → cost map → arc → speed) and the streaming runner
with its outputs and latency report (``creste-lab run``)."""

from creste_lab.runtime.contract import ContractError, check_frame
from creste_lab.runtime.pipeline import STAGES, CrestePipeline, FrameResult, RuntimeConfig, lidar_obstacles
from creste_lab.runtime.runner import PathGuidance, RunReport, run_stream
from creste_lab.runtime.sources import Skipped, coda_frames

__all__ = ["ContractError", "check_frame", "STAGES", "CrestePipeline", "FrameResult", "RuntimeConfig", "lidar_obstacles",
           "PathGuidance", "RunReport", "run_stream", "Skipped", "coda_frames"]
