"""Moving pedestrians and cars: closed-form tracks along the world's footways and roads.

Each agent follows a fixed route polyline at constant speed, either back and forth
(``"pingpong"``) or round a closed loop (``"loop"``). Its pose is a closed-form function of
time, so :meth:`AgentSet.boxes_at` can produce frame ``k`` without simulating frames ``< k`` and
two runs with the same seed agree bit for bit.

- Pedestrians walk their footway with a small constant lateral offset; the route is trimmed to
  the longest stretch whose centre line stays on walkable cells.
- Cars keep to a lane ``lane_offset_m`` beside their road's centre line and never leave road or
  crosswalk cells: every sample of a route is checked with the whole box. In order of
  preference a car loops round the right-hand lane of a closed road, loops round both
  right-hand lanes joined by U-turns (where the turning box fits on the road), drives one lane
  back and forth (turning round in place at the ends), or, on roads too narrow for two lanes,
  drives the centre line back and forth.

Instance ids are ``id_base, id_base + 1, …`` (pedestrians first), disjoint from static ids.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from creste_lab.polyline import arc_length_m, polyline_length_m
from creste_lab.sim.scene import AgentBox, Terrain, World

__all__ = ["DEFAULT_ID_BASE", "DRIVABLE", "WALKABLE", "AgentSet", "AgentTrack", "keep_clear_of"]

logger = logging.getLogger(__name__)

WALKABLE = (Terrain.SIDEWALK, Terrain.FOOTWAY, Terrain.CROSSWALK, Terrain.RAMP)
"""Classes a pedestrian's centre may stand on."""
DRIVABLE = (Terrain.ROAD, Terrain.CROSSWALK)
"""Classes every part of a car's box may cover."""
DEFAULT_ID_BASE = 1_000_000
"""First agent instance id (static ids stay below it)."""

_STATE_FORMAT = "creste_lab.agents/1"
_CAR_PALETTE = (
    (205, 205, 210),
    (30, 30, 35),
    (240, 240, 240),
    (150, 25, 25),
    (25, 55, 125),
    (90, 90, 95),
    (60, 95, 60),
)


def keep_clear_of(
    boxes: Sequence[AgentBox], robot_xy: np.ndarray | Sequence[float], clearance_m: float
) -> list[AgentBox]:
    """Agents step aside for the robot: a box nearer than ``clearance_m`` to the robot's centre moves sideways.

    The tracks ignore the robot, so in a crowd they walk straight through it. Here a box passes the
    robot the way a person does: it moves across its heading, away from the robot's side, until its
    nearest point is exactly ``clearance_m`` from ``robot_xy``. In the box frame (robot at ``(lx, ly)``,
    half-extents ``a, b``) the lateral gap it keeps is ``b + sqrt(c² − max(0, |lx| − a)²)``, which is
    continuous along the track, so an agent walking past the robot still moves smoothly from frame to
    frame. Only where the robot crosses an agent's own line while it is that near does the agent switch
    sides (a jump of at most twice that gap). Heading and size are kept; boxes already clear are
    returned unchanged (the same objects). A sideways step may cross walkable or drivable cells.

    Example:
        >>> b = AgentBox(Terrain.PEDESTRIAN, 1, (0.0, 0.5), 0.0, 0.4, 0.4, 1.7, (0, 0, 0))
        >>> keep_clear_of([b], (0.0, 0.0), 1.0)[0].xy_m  # 0.2 half-width + 1.0 clearance to the left
        (0.0, 1.2)
    """
    if not clearance_m >= 0:
        raise ValueError(f"keep_clear_of: clearance_m must be >= 0, got {clearance_m}")
    px, py = (float(v) for v in robot_xy)
    out: list[AgentBox] = []
    for b in boxes:
        c, s = math.cos(b.yaw_rad), math.sin(b.yaw_rad)
        dx, dy = px - b.xy_m[0], py - b.xy_m[1]
        lx, ly = c * dx + s * dy, -s * dx + c * dy  # the robot in the box frame
        ha, hb = 0.5 * b.length_m, 0.5 * b.width_m
        along = max(0.0, abs(lx) - ha)
        if along >= clearance_m:
            out.append(b)
            continue
        gap = hb + math.sqrt(clearance_m**2 - along**2)
        if abs(ly) >= gap:
            out.append(b)
            continue
        side = 1.0 if ly <= 0 else -1.0  # the box moves to the side away from the robot (its left when level)
        move = side * (gap - abs(ly))
        x, y = b.xy_m[0] - s * move, b.xy_m[1] + c * move
        out.append(replace(b, xy_m=(round(x, 12), round(y, 12))))
    return out


# --------------------------------------------------------------------------------------------
# One agent
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AgentTrack:
    """One moving agent: its box and a closed-form motion along a route."""

    kind: Terrain
    """:attr:`Terrain.PEDESTRIAN` or :attr:`Terrain.CAR`."""
    instance_id: int
    """Unique instance id (≥ the set's ``id_base``)."""
    route_xy_m: np.ndarray
    """(K, 2) float64 world-frame route of the box centre; for ``"loop"`` the last point equals the first."""
    mode: str
    """``"pingpong"`` (back and forth) or ``"loop"`` (round the closed route)."""
    speed_mps: float
    """Constant speed along the route, m/s."""
    phase_m: float
    """Distance travelled along the cycle at t = 0, metres, in ``[0, cycle_m)``."""
    length_m: float
    """Box extent along the heading, metres."""
    width_m: float
    """Box extent across the heading, metres."""
    height_m: float
    """Box height, metres."""
    rgb: tuple[int, int, int]
    """Body colour."""

    def __post_init__(self) -> None:
        route = np.asarray(self.route_xy_m, dtype=np.float64)
        if route.ndim != 2 or route.shape[1] != 2 or len(route) < 2 or not np.all(np.isfinite(route)):
            raise ValueError(f"AgentTrack.route_xy_m: expected finite (K>=2, 2), got {route.shape}")
        object.__setattr__(self, "route_xy_m", route)
        if self.kind not in (Terrain.PEDESTRIAN, Terrain.CAR):
            raise ValueError(f"AgentTrack.kind must be PEDESTRIAN or CAR, got {self.kind!r}")
        if self.mode not in ("pingpong", "loop"):
            raise ValueError(f"AgentTrack.mode must be 'pingpong' or 'loop', got {self.mode!r}")
        if self.mode == "loop" and np.linalg.norm(route[0] - route[-1]) > 1e-6:
            raise ValueError("AgentTrack: a 'loop' route must end where it starts")
        if not (self.speed_mps >= 0 and self.length_m > 0 and self.width_m > 0 and self.height_m > 0):
            raise ValueError("AgentTrack: speed must be >= 0 and box dimensions > 0")
        if self.route_length_m <= 0:
            raise ValueError("AgentTrack: the route has zero length")

    @property
    def route_length_m(self) -> float:
        """Length of the route polyline, metres."""
        return polyline_length_m(self.route_xy_m)

    @property
    def cycle_m(self) -> float:
        """Distance of one full cycle: twice the route for ``"pingpong"``, once for ``"loop"``."""
        return self.route_length_m * (2.0 if self.mode == "pingpong" else 1.0)

    def pose_at(self, t_s: float, *, s_vert: np.ndarray | None = None) -> tuple[float, float, float]:
        """Centre ``(x_m, y_m)`` and heading ``yaw_rad`` at time ``t_s`` (any real t, pure function).

        The heading is that of the chord over ±``length_m``/2 around the centre (turning smoothly
        through route vertices); a ping-pong agent turns round (yaw + π) at the route's ends.
        ``s_vert``: the route's vertex arc lengths, if the caller keeps them (a tracker evaluating the
        same agents every tick), else they are computed.
        """
        s_vert = arc_length_m(self.route_xy_m) if s_vert is None else s_vert
        total = s_vert[-1]
        u = (self.phase_m + self.speed_mps * float(t_s)) % self.cycle_m
        backwards = self.mode == "pingpong" and u > total
        if backwards:
            u = 2.0 * total - u
        pts, tan = _route_pose(self.route_xy_m, s_vert, np.array([u]), 0.5 * self.length_m, self.mode == "loop")
        yaw = math.atan2(tan[0, 1], tan[0, 0]) + (math.pi if backwards else 0.0)
        yaw = (yaw + math.pi) % (2.0 * math.pi) - math.pi
        return float(pts[0, 0]), float(pts[0, 1]), float(yaw)

    def box_at(self, t_s: float, *, s_vert: np.ndarray | None = None) -> AgentBox:
        """The agent's :class:`AgentBox` at time ``t_s`` (``s_vert`` as in :meth:`pose_at`)."""
        x, y, yaw = self.pose_at(t_s, s_vert=s_vert)
        return AgentBox(
            kind=self.kind, instance_id=self.instance_id, xy_m=(x, y), yaw_rad=yaw, length_m=self.length_m,
            width_m=self.width_m, height_m=self.height_m, rgb=self.rgb,
        )  # fmt: skip

    def to_dict(self) -> dict:
        """JSON-serialisable description (inverse: :meth:`from_dict`)."""
        return {
            "kind": self.kind.name,
            "instance_id": int(self.instance_id),
            "route_xy_m": self.route_xy_m.tolist(),
            "mode": self.mode,
            "speed_mps": float(self.speed_mps),
            "phase_m": float(self.phase_m),
            "length_m": float(self.length_m),
            "width_m": float(self.width_m),
            "height_m": float(self.height_m),
            "rgb": [int(c) for c in self.rgb],
        }

    @classmethod
    def from_dict(cls, d: dict) -> AgentTrack:
        """Rebuild a track from :meth:`to_dict` output."""
        try:
            return cls(
                kind=Terrain[d["kind"]], instance_id=int(d["instance_id"]), route_xy_m=np.asarray(d["route_xy_m"], np.float64),
                mode=str(d["mode"]), speed_mps=float(d["speed_mps"]), phase_m=float(d["phase_m"]),
                length_m=float(d["length_m"]), width_m=float(d["width_m"]), height_m=float(d["height_m"]),
                rgb=tuple(int(c) for c in d["rgb"]),  # type: ignore[arg-type]  # 3 ints, checked below
            )  # fmt: skip
        except KeyError as e:
            raise ValueError(f"AgentTrack.from_dict: missing key {e}") from None


# --------------------------------------------------------------------------------------------
# Route construction
# --------------------------------------------------------------------------------------------


def _clean(xy: np.ndarray) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64)
    if len(xy) < 2:
        return xy
    keep = np.ones(len(xy), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6
    return xy[keep]


def _offset(xy: np.ndarray, offset_m: float) -> np.ndarray:
    """Shift a polyline sideways by ``offset_m`` (positive = left of the direction of travel).

    Vertices move along the bisector of their two segment normals, lengthened by 1/cos(half the
    turn) (capped at 2) so that straight parts keep their exact offset.
    """
    if offset_m == 0.0:
        return xy.copy()
    xy = _clean(xy)  # zero-length segments have no normal
    if len(xy) < 2:
        return xy.copy()
    d = np.diff(xy, axis=0)
    n_seg = np.stack([-d[:, 1], d[:, 0]], axis=-1) / np.linalg.norm(d, axis=1, keepdims=True)
    n_vert = np.concatenate([n_seg[:1], n_seg[:-1] + n_seg[1:], n_seg[-1:]], axis=0)
    norm = np.linalg.norm(n_vert, axis=1, keepdims=True)
    n_vert = np.where(norm > 1e-9, n_vert / np.maximum(norm, 1e-12), np.concatenate([n_seg, n_seg[-1:]])[: len(xy)])
    cos_half = np.ones((len(xy), 1))
    cos_half[1:-1, 0] = np.abs(np.sum(n_vert[1:-1] * n_seg[:-1], axis=1))
    return xy + offset_m * n_vert / np.maximum(cos_half, 0.5)


def _route_pose(
    route: np.ndarray, s_vert: np.ndarray, s: np.ndarray, half_chord_m: float, loop: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Points (M, 2) at arc lengths ``s`` and unit headings (M, 2) of the chord over ±``half_chord_m``.

    The chord is wrapped round a loop and clipped at the ends of an open route; this is the
    heading :meth:`AgentTrack.pose_at` gives a box, so route checks probe the same footprint.
    """
    total = s_vert[-1]
    half = min(half_chord_m, 0.5 * total)
    if loop:
        a, b = (s - half) % total, (s + half) % total
    else:
        a, b = np.maximum(0.0, s - half), np.minimum(total, s + half)

    def at(q: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(q, s_vert, route[:, 0]), np.interp(q, s_vert, route[:, 1])], axis=-1)

    d = at(b) - at(a)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    seg = np.clip(np.searchsorted(s_vert, s, side="right") - 1, 0, len(route) - 2)
    local = route[seg + 1] - route[seg]
    d = np.where(norm > 1e-9, d, local)  # degenerate chord (e.g. a loop of one chord length)
    return at(s), d / np.linalg.norm(d, axis=1, keepdims=True)


def _sample(
    xy: np.ndarray, step_m: float, half_chord_m: float = 0.0, loop: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc lengths (M,), points (M, 2) and headings (M, 2) every ``step_m`` along a polyline."""
    s_vert = arc_length_m(xy)
    s = np.append(np.arange(0.0, s_vert[-1], step_m), s_vert[-1])
    pts, tan = _route_pose(xy, s_vert, s, half_chord_m, loop)
    return s, pts, tan


def _on_classes(world: World, pts: np.ndarray, classes: Sequence[int]) -> np.ndarray:
    """(...,) mask of points inside the raster on a cell of one of ``classes``."""
    ij, inside = world.grid.world_to_index(pts)
    ok = np.zeros(pts.shape[:-1], dtype=bool)
    ok[inside] = np.isin(world.terrain[ij[inside][:, 0], ij[inside][:, 1]], np.asarray(classes, dtype=np.uint8))
    return ok


def _footprint_ok(
    world: World, pts: np.ndarray, tangents: np.ndarray, length_m: float, width_m: float, classes
) -> np.ndarray:
    """(M,) whether the box centred at each point, aligned with its tangent, covers only ``classes``.

    The box is probed at its centre, corners and along its edges every ≤ half a cell.
    """
    res = world.grid.resolution_m
    nl = max(2, math.ceil(length_m / (0.5 * res)) + 1)
    nw = max(2, math.ceil(width_m / (0.5 * res)) + 1)
    a = np.linspace(-0.5 * length_m, 0.5 * length_m, nl)
    b = np.linspace(-0.5 * width_m, 0.5 * width_m, nw)
    probes = np.concatenate(
        [np.stack([a, np.full(nl, b[0])], -1), np.stack([a, np.full(nl, b[-1])], -1),
         np.stack([np.full(nw, a[0]), b], -1), np.stack([np.full(nw, a[-1]), b], -1), [[0.0, 0.0]]]
    )  # fmt: skip
    normals = np.stack([-tangents[:, 1], tangents[:, 0]], axis=-1)
    world_pts = pts[:, None, :] + probes[None, :, :1] * tangents[:, None, :] + probes[None, :, 1:] * normals[:, None, :]
    return np.all(_on_classes(world, world_pts, classes), axis=1)


def _longest_run(ok: np.ndarray) -> tuple[int, int]:
    """[i0, i1] (inclusive) of the longest run of True; (-1, -1) if none."""
    if not ok.any():
        return -1, -1
    padded = np.concatenate([[False], ok, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    starts, stops = edges[::2], edges[1::2] - 1
    k = int(np.argmax(stops - starts))
    return int(starts[k]), int(stops[k])


def _cut(xy: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The part of a polyline between arc lengths ``s0 < s1``."""
    s_vert = arc_length_m(xy)
    inner = (s_vert > s0) & (s_vert < s1)
    ends = np.stack([[np.interp(s, s_vert, xy[:, 0]), np.interp(s, s_vert, xy[:, 1])] for s in (s0, s1)])
    return _clean(np.concatenate([ends[:1], xy[inner], ends[1:]], axis=0))


def _valid_stretch(
    world: World, xy: np.ndarray, ok_fn, *, trim_m: float, min_m: float, step_m: float
) -> np.ndarray | None:
    """The longest stretch of ``xy`` whose samples pass ``ok_fn``, trimmed by ``trim_m`` at both ends."""
    xy = _clean(xy)
    if len(xy) < 2:
        return None
    s, pts, tan = _sample(xy, step_m)
    i0, i1 = _longest_run(ok_fn(pts, tan))
    if i0 < 0:
        return None
    s0, s1 = s[i0] + trim_m, s[i1] - trim_m
    if s1 - s0 < min_m:
        return None
    return _cut(xy, s0, s1)


def _u_turn(end: np.ndarray, tangent: np.ndarray, radius_m: float, n: int = 12) -> np.ndarray:
    """Semicircle from the right lane (end − r·left) to the left lane (end + r·left), bulging ahead."""
    left = np.array([-tangent[1], tangent[0]])
    phi = np.linspace(0.0, math.pi, n)
    return end + radius_m * (-np.cos(phi)[:, None] * left + np.sin(phi)[:, None] * tangent)


def _car_loop(centre: np.ndarray, lane_m: float) -> np.ndarray:
    """Closed route: right lane forward, U-turn, right lane back, U-turn."""
    fwd = _offset(centre, -lane_m)
    back = _offset(centre[::-1], -lane_m)
    t_end = centre[-1] - centre[-2]
    t_start = centre[0] - centre[1]
    loop = np.concatenate(
        [fwd, _u_turn(centre[-1], t_end / np.linalg.norm(t_end), lane_m)[1:-1], back,
         _u_turn(centre[0], t_start / np.linalg.norm(t_start), lane_m)[1:-1], fwd[:1]]
    )  # fmt: skip
    return _clean(loop)


# --------------------------------------------------------------------------------------------
# The set of agents
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AgentSet:
    """All moving agents of one world; poses are closed-form functions of time."""

    tracks: tuple[AgentTrack, ...]
    """The agents, pedestrians first, ids increasing."""
    id_base: int = DEFAULT_ID_BASE
    """First instance id; every track's id is ≥ it."""

    def __post_init__(self) -> None:
        ids = [t.instance_id for t in self.tracks]
        if len(set(ids)) != len(ids):
            raise ValueError("AgentSet: instance ids must be unique")
        if ids and min(ids) < self.id_base:
            raise ValueError(f"AgentSet: instance ids must be >= id_base={self.id_base}, got {min(ids)}")

    def __len__(self) -> int:
        return len(self.tracks)

    @classmethod
    def spawn(
        cls,
        world: World,
        rng: np.random.Generator,
        *,
        num_pedestrians: int,
        num_cars: int,
        id_base: int = DEFAULT_ID_BASE,
        pedestrian_speed_mps: tuple[float, float] = (1.0, 1.5),
        car_speed_mps: tuple[float, float] = (4.0, 8.0),
        pedestrian_offset_m: float = 0.3,
        lane_offset_m: float = 1.75,
        min_route_m: float = 5.0,
    ) -> AgentSet:
        """Place pedestrians on ``world.footways`` and cars on ``world.roads``, deterministically by ``rng``.

        Each agent picks a way with probability proportional to its usable length. Pedestrians
        (0.4–0.6 × 0.45–0.6 × 1.55–1.9 m, 1.0–1.5 m/s by default) get a lateral offset drawn in
        ±``pedestrian_offset_m`` (dropped when it would leave walkable cells) and a random start
        phase. Cars (4.2–4.7 × 1.7–1.9 × 1.4–1.6 m, 4–8 m/s) take the first route option of their
        road that fits (see the module docstring). The cars of one road share its speed, take its
        lanes in turn and are spread evenly over the cycle, so cars in a loop never overlap (two
        ping-pong cars in one lane do pass through each other, halfway along it).

        Args:
            world: the world (its ``footways``, ``roads``, ``terrain`` and ``grid`` are read).
            rng: the random generator (consumed).
            num_pedestrians: number of pedestrians.
            num_cars: number of cars.
            id_base: first instance id.
            pedestrian_speed_mps: (min, max) walking speed.
            car_speed_mps: (min, max) driving speed.
            pedestrian_offset_m: largest lateral offset of a pedestrian from its footway.
            lane_offset_m: distance of a lane centre from the road centre line.
            min_route_m: shortest usable stretch of a way, metres.

        Returns:
            The :class:`AgentSet`.

        Raises:
            ValueError: on negative counts, or when agents are asked for but no footway (road)
                has a usable stretch of ``min_route_m`` on walkable (drivable) cells.
        """
        if num_pedestrians < 0 or num_cars < 0:
            raise ValueError(f"AgentSet.spawn: counts must be >= 0, got {num_pedestrians}, {num_cars}")
        res = world.grid.resolution_m
        walk = tuple(int(c) for c in WALKABLE)
        drive = tuple(int(c) for c in DRIVABLE)
        tracks: list[AgentTrack] = []
        next_id = id_base

        if num_pedestrians:
            ped_ok = lambda pts, tan: _on_classes(world, pts, walk)
            bases = [
                _valid_stretch(world, f, ped_ok, trim_m=0.3, min_m=min_route_m, step_m=0.5 * res)
                for f in world.footways
            ]
            usable = [b for b in bases if b is not None]
            if not usable:
                raise ValueError(
                    f"AgentSet.spawn: {num_pedestrians} pedestrians asked, but none of the {len(world.footways)} "
                    f"footways has a {min_route_m} m stretch on walkable cells"
                )
            weights = np.array([arc_length_m(b)[-1] for b in usable])
            for _ in range(num_pedestrians):
                base = usable[int(rng.choice(len(usable), p=weights / weights.sum()))]
                offset = float(rng.uniform(-pedestrian_offset_m, pedestrian_offset_m))
                route = _offset(base, offset)
                _s, pts, _ = _sample(route, 0.5 * res)
                if not ped_ok(pts, None).all():
                    route = base
                speed = float(rng.uniform(*pedestrian_speed_mps))
                length, width, height = rng.uniform((0.4, 0.45, 1.55), (0.6, 0.6, 1.9))
                rgb = tuple(int(c) for c in rng.integers(25, 231, size=3))
                track = AgentTrack(
                    kind=Terrain.PEDESTRIAN, instance_id=next_id, route_xy_m=route, mode="pingpong", speed_mps=speed,
                    phase_m=0.0, length_m=float(length), width_m=float(width), height_m=float(height), rgb=rgb,  # type: ignore[arg-type]  # 3 ints
                )  # fmt: skip
                tracks.append(replace(track, phase_m=float(rng.uniform(0.0, track.cycle_m))))
                next_id += 1

        if num_cars:
            dims = rng.uniform((4.2, 1.7, 1.4), (4.7, 1.9, 1.6), size=(num_cars, 3))
            car_len, car_wid = float(dims[:, 0].max()), float(dims[:, 1].max())
            options = [_car_routes(world, r, drive, lane_offset_m, car_len, car_wid, min_route_m) for r in world.roads]
            usable_r = [o for o in options if o]
            if not usable_r:
                raise ValueError(
                    f"AgentSet.spawn: {num_cars} cars asked, but none of the {len(world.roads)} roads has a "
                    f"{min_route_m} m stretch where a {car_len:.1f} × {car_wid:.1f} m car stays on road/crosswalk cells"
                )
            weights = np.array([arc_length_m(o[0][0])[-1] for o in usable_r])
            choice = rng.choice(len(usable_r), size=num_cars, p=weights / weights.sum())
            for k in sorted({int(c) for c in choice}):
                members = np.flatnonzero(choice == k)
                speed = float(rng.uniform(*car_speed_mps))
                shift = float(rng.uniform(0.0, 1.0))
                for j, m in enumerate(members):
                    # Lanes in turn; cars sharing a lane share the road's speed and are spread
                    # evenly over the cycle (in a loop they never meet).
                    route, mode = usable_r[k][j % len(usable_r[k])]
                    cycle = arc_length_m(route)[-1] * (2.0 if mode == "pingpong" else 1.0)
                    per_lane = -(-len(members) // len(usable_r[k]))
                    phase = (shift + (j // len(usable_r[k])) / per_lane) % 1.0 * cycle
                    base_rgb = np.array(_CAR_PALETTE[int(rng.integers(len(_CAR_PALETTE)))])
                    rgb = tuple(int(c) for c in np.clip(base_rgb + rng.integers(-15, 16, size=3), 0, 255))
                    tracks.append(
                        AgentTrack(
                            kind=Terrain.CAR, instance_id=next_id, route_xy_m=route, mode=mode, speed_mps=speed,
                            phase_m=phase, length_m=float(dims[m, 0]), width_m=float(dims[m, 1]),
                            height_m=float(dims[m, 2]), rgb=rgb,  # type: ignore[arg-type]  # 3 ints
                        )
                    )  # fmt: skip
                    next_id += 1
        return cls(tracks=tuple(tracks), id_base=id_base)

    def poses_at(self, t_s: float) -> np.ndarray:
        """(N, 3) ``(x_m, y_m, yaw_rad)`` of every agent at time ``t_s``, in track order."""
        return np.array([t.pose_at(t_s) for t in self.tracks], dtype=np.float64).reshape(-1, 3)

    def boxes_at(self, t_s: float) -> list[AgentBox]:
        """Every agent's :class:`AgentBox` at time ``t_s`` (a pure function of ``t_s``)."""
        return [t.box_at(t_s) for t in self.tracks]

    def state_dict(self) -> dict:
        """JSON-serialisable description of the set (inverse: :meth:`from_dict`)."""
        return {"format": _STATE_FORMAT, "id_base": int(self.id_base), "agents": [t.to_dict() for t in self.tracks]}

    @classmethod
    def from_dict(cls, d: dict) -> AgentSet:
        """Rebuild a set from :meth:`state_dict` output (e.g. after a JSON round trip)."""
        if d.get("format") != _STATE_FORMAT:
            raise ValueError(f"AgentSet.from_dict: expected format {_STATE_FORMAT!r}, got {d.get('format')!r}")
        return cls(tracks=tuple(AgentTrack.from_dict(a) for a in d["agents"]), id_base=int(d["id_base"]))


def _car_routes(
    world: World, road: np.ndarray, drive: tuple[int, ...], lane_m: float, car_len: float, car_wid: float, min_m: float
) -> list[tuple[np.ndarray, str]]:
    """The ways a car can use one road, as (route, mode) pairs; empty if none fits.

    In order of preference: the right-hand lane of a closed road (loop); both right-hand lanes
    joined by U-turns (loop), where the turning box stays on the road; each lane back and forth
    (ping-pong: the box turns round in place at the ends, covering the same footprint); the
    centre line back and forth, for roads too narrow for two lanes. Every sample of a returned
    route keeps the whole box on ``drive`` cells.
    """
    res = world.grid.resolution_m
    step = res
    half = 0.5 * car_len
    road = _clean(np.asarray(road, dtype=np.float64))
    if len(road) < 2:
        return []

    def fits(route: np.ndarray, loop: bool) -> bool:
        if len(route) < 2 or not arc_length_m(route)[-1] > 1e-9:  # an inward lane offset of a tiny closed road collapses
            return False
        _, pts, tan = _sample(route, step, half, loop=loop)
        return bool(_footprint_ok(world, pts, tan, car_len, car_wid, drive).all())

    if np.linalg.norm(road[0] - road[-1]) < 1.0:
        loop = _offset(np.concatenate([road[:-1], road[:1]]), -lane_m)
        loop[-1] = loop[0]
        if fits(loop, True):
            return [(loop, "loop")]
    both_lanes = lambda pts, tan: _footprint_ok(world, pts, tan, car_len, 2.0 * lane_m + car_wid, drive)
    centre = _valid_stretch(world, road, both_lanes, trim_m=0.5 * res, min_m=min_m, step_m=step)
    if centre is not None:
        s_total = arc_length_m(centre)[-1]
        if s_total - 2.0 * (lane_m + half) >= min_m:
            loop = _car_loop(_cut(centre, lane_m + half, s_total - lane_m - half), lane_m)
            if fits(loop, True):
                return [(loop, "loop")]
        lanes = [
            (lane, "pingpong") for lane in (_offset(centre, -lane_m), _offset(centre, lane_m)) if fits(lane, False)
        ]
        if lanes:
            return lanes
    one_lane = lambda pts, tan: _footprint_ok(world, pts, tan, car_len, car_wid, drive)
    centre = _valid_stretch(world, road, one_lane, trim_m=0.5 * res, min_m=min_m, step_m=step)
    if centre is not None and fits(centre, False):  # heading chords at bends may still swing the box off
        return [(centre, "pingpong")]
    return []
