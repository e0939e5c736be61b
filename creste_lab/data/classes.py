"""The semantic class vocabulary of ground-truth maps and label sets.

One integer per terrain or object class (uint8 in rasters). The embedded world paints its cells with these, the
ground-truth files of a generated sequence (``sim_gt/``) store them, and the evaluations (label quality, reward
ranking per class pair, probes) read them. A user's own ground truth (a surveyed semantic map, say) uses the same
numbers to be scored the same way.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = ["Terrain", "DYNAMIC_CLASSES"]


class Terrain(IntEnum):
    """Terrain / object class of a map cell (uint8 in rasters)."""

    UNKNOWN = 0
    ROAD = 1
    SIDEWALK = 2
    FOOTWAY = 3
    CROSSWALK = 4
    GRASS = 5
    DIRT = 6
    BUILDING = 7
    CURB = 8
    RAMP = 9
    POLE = 10
    TREE = 11
    BENCH = 12
    PARKED_CAR = 13
    PEDESTRIAN = 14
    CAR = 15


DYNAMIC_CLASSES = (Terrain.PEDESTRIAN, Terrain.CAR)
"""Classes that move (they appear only in per-frame ground truth, never in a static map)."""
