"""Deterministic raster and polyline helpers shared by the world-building steps of :mod:`creste_lab.sim.world`.

Seeded random streams (:func:`_rng`), polyline resampling and clipping, fractal value noise, exact distance
transforms and :class:`_Painter`, the ``cv2`` fixed-point rasteriser onto world-raster arrays. Everything here is
byte-deterministic: random numbers come only from ``np.random.Generator(PCG64)`` streams, array maths uses
+ − × ÷, ``sqrt``, ``floor`` and integer ops, and rasterisation is ``cv2``'s integer fixed-point drawing.
"""

from __future__ import annotations

import math
import zlib

import cv2
import numpy as np
from scipy import ndimage

from creste_lab.geometry import RasterGrid
from creste_lab.sim.osm_features import _Area

_SHIFT = 4  # cv2 fixed-point bits: vertices are placed to 1/16 of a cell

# Stream ids of the independent random generators (adding draws to one leaves the others unchanged).
_STREAMS = {"fill": 1, "heights": 2, "trees": 3, "benches": 4, "cars": 5, "texture": 6, "colours": 7, "palette": 8}


# --------------------------------------------------------------------------------------------
# Random streams and polylines
# --------------------------------------------------------------------------------------------


def _rng(seed: int, name: str, stream: str) -> np.random.Generator:
    """An independent PCG64 stream for (seed, area name, purpose)."""
    ss = np.random.SeedSequence([int(seed), zlib.crc32(name.encode("utf-8")), _STREAMS[stream]])
    return np.random.Generator(np.random.PCG64(ss))


def _seg_lengths(xy: np.ndarray) -> np.ndarray:
    d = np.diff(xy, axis=0)
    return np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])


def _resample(xy: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resample a polyline every ``step_m`` along its length.

    Returns:
        ``(points (M, 2), unit tangents (M, 2), arc length (M,))``; M = 0 for a degenerate line.
    """
    seg = _seg_lengths(xy)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    if total < 1e-6:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
    n = max(int(total // step_m) + 1, 2)
    s = np.linspace(0.0, total, n)
    pts = np.stack([np.interp(s, cum, xy[:, 0]), np.interp(s, cum, xy[:, 1])], -1)
    tan = np.empty_like(pts)
    tan[1:-1] = pts[2:] - pts[:-2]
    tan[0] = pts[1] - pts[0]
    tan[-1] = pts[-1] - pts[-2]
    norm = np.sqrt(tan[:, 0] * tan[:, 0] + tan[:, 1] * tan[:, 1])
    norm[norm < 1e-12] = 1.0
    return pts, tan / norm[:, None], s


def _clip_polyline(xy: np.ndarray, lo: float, hi: float) -> list[np.ndarray]:
    """Clip a polyline to the square ``[lo, hi]²`` (Liang–Barsky per segment); returns the inside pieces."""
    pieces: list[np.ndarray] = []
    cur: list[tuple[float, float]] = []

    def flush() -> None:
        if len(cur) >= 2:
            pieces.append(np.asarray(cur, dtype=np.float64))
        cur.clear()

    for (x0, y0), (x1, y1) in zip(xy[:-1].tolist(), xy[1:].tolist()):
        dx, dy = x1 - x0, y1 - y0
        t0, t1 = 0.0, 1.0
        ok = True
        for p, q in ((-dx, x0 - lo), (dx, hi - x0), (-dy, y0 - lo), (dy, hi - y0)):
            if p == 0.0:
                if q < 0.0:
                    ok = False
                    break
                continue
            r = q / p
            if p < 0.0:
                t0 = max(t0, r)
            else:
                t1 = min(t1, r)
        if not ok or t0 > t1:
            flush()
            continue
        a = (x0 + t0 * dx, y0 + t0 * dy)
        b = (x0 + t1 * dx, y0 + t1 * dy)
        if cur and t0 == 0.0:
            cur.append(b)
        else:
            flush()
            cur.extend([a, b])
        if t1 < 1.0:
            flush()
    flush()
    return [p for p in pieces if float(_seg_lengths(p).sum()) > 1e-3]


def _runs(mask: np.ndarray, min_len: int) -> list[tuple[int, int]]:
    """[start, stop) index runs of True in a 1-D mask, at least ``min_len`` long."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    starts = np.flatnonzero(d == 1)
    stops = np.flatnonzero(d == -1)
    return [(int(a), int(b)) for a, b in zip(starts, stops) if b - a >= min_len]


def _extend(xy: np.ndarray, by_m: float) -> np.ndarray:
    """Lengthen a polyline at both ends along its end segments."""
    out = xy.copy()
    for end, nxt in ((0, 1), (-1, -2)):
        d = xy[end] - xy[nxt]
        n = math.sqrt(float(d[0] * d[0] + d[1] * d[1]))
        if n > 1e-9:
            out[end] = xy[end] + d * (by_m / n)
    return out


# --------------------------------------------------------------------------------------------
# Rasters
# --------------------------------------------------------------------------------------------


def _value_noise(rng: np.random.Generator, grid: RasterGrid, scale_m: float, octaves: int) -> np.ndarray:
    """(ny, nx) float32 fractal value noise in [0, 1] (smoothstep-bilinear lattice, halving scale per octave)."""
    out = np.zeros(grid.shape, np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        s = scale_m / (2.0**o)
        gx = (np.arange(grid.nx) + 0.5) * (grid.resolution_m / s)
        gy = (np.arange(grid.ny) + 0.5) * (grid.resolution_m / s)
        lx = np.floor(gx).astype(np.int64)
        ly = np.floor(gy).astype(np.int64)
        fx = (gx - lx).astype(np.float32)
        fy = (gy - ly).astype(np.float32)
        fx = fx * fx * (np.float32(3.0) - np.float32(2.0) * fx)
        fy = fy * fy * (np.float32(3.0) - np.float32(2.0) * fy)
        lat = rng.random((int(ly[-1]) + 2, int(lx[-1]) + 2), dtype=np.float32)
        a = lat[:, lx] * (np.float32(1.0) - fx) + lat[:, lx + 1] * fx  # along x: (Ly, nx)
        v = a[ly] * (np.float32(1.0) - fy)[:, None] + a[ly + 1] * fy[:, None]
        out += np.float32(amp) * v
        total += amp
        amp *= 0.5
    out *= np.float32(1.0 / total)
    return out


def _distance_to(mask: np.ndarray, resolution_m: float) -> np.ndarray:
    """(ny, nx) float64 exact distance (m) from every cell centre to the nearest True cell (+inf if none)."""
    if not mask.any():
        return np.full(mask.shape, np.inf)
    ft = ndimage.distance_transform_edt(~mask, return_distances=False, return_indices=True)
    dy = ft[0] - np.arange(mask.shape[0], dtype=np.int32)[:, None]
    dx = ft[1] - np.arange(mask.shape[1], dtype=np.int32)[None, :]
    return np.sqrt((dy * dy + dx * dx).astype(np.float64)) * resolution_m


class _Painter:
    """cv2 rasterisation onto world-raster arrays (indexed ``[iy, ix]``)."""

    def __init__(self, grid: RasterGrid) -> None:
        self.grid = grid
        self.res = grid.resolution_m

    def pts(self, xy: np.ndarray) -> np.ndarray:
        """(K, 2) world metres → (K, 1, 2) int32 cv2 fixed-point (col, row); cell centres sit on integers."""
        c = (xy[:, 0] - self.grid.x0_m) / self.res - 0.5
        r = (xy[:, 1] - self.grid.y0_m) / self.res - 0.5
        return np.round(np.stack([c, r], -1) * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)

    def cells(self, width_m: float) -> int:
        return max(1, int(round(width_m / self.res)))

    def line(self, img: np.ndarray, xy: np.ndarray, width_m: float, value: int) -> None:
        if len(xy) >= 2:
            cv2.polylines(img, [self.pts(xy)], False, int(value), self.cells(width_m), cv2.LINE_8, _SHIFT)

    def poly(self, img: np.ndarray, xy: np.ndarray, value: int) -> None:
        if len(xy) >= 3:
            cv2.fillPoly(img, [self.pts(xy)], int(value), cv2.LINE_8, _SHIFT)

    def area(self, img: np.ndarray, a: _Area, value: int) -> None:
        """Fill an area's outer rings minus its holes with ``value`` (other pixels untouched)."""
        if not a.inners:
            for ring in a.outers:
                self.poly(img, ring, value)
            return
        allxy = np.concatenate(a.outers)
        (iy0, ix0), _ = self.grid.world_to_index(allxy.min(axis=0))
        (iy1, ix1), _ = self.grid.world_to_index(allxy.max(axis=0))
        iy0, ix0 = max(int(iy0), 0), max(int(ix0), 0)
        iy1, ix1 = min(int(iy1) + 2, self.grid.ny), min(int(ix1) + 2, self.grid.nx)
        if iy0 >= iy1 or ix0 >= ix1:
            return
        local = np.zeros((iy1 - iy0, ix1 - ix0), np.uint8)
        shift = np.array([ix0, iy0], np.int32) << _SHIFT  # exact: the same cells as on the full raster
        for rings, v in ((a.outers, 1), (a.inners, 0)):
            for ring in rings:
                if len(ring) >= 3:
                    cv2.fillPoly(local, [self.pts(ring) - shift], v, cv2.LINE_8, _SHIFT)
        img[iy0:iy1, ix0:ix1][local > 0] = value
