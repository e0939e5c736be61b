"""The areas of the embedded world: square patches of the Helsinki extract and their splits.

In-distribution (``"train"``) areas and held-out (``"heldout"``) areas sit in different
neighbourhoods of the extract (lon 24.935–24.953, lat 60.164–60.179) and do not overlap. Held-out
areas also look different: another palette seed, low evening sun or flat overcast light, another sky.
Every area holds OSM sidewalks, footways and crossings (checked when the centres were chosen by
counting ways in 200 m windows of the extract).

Example:
    >>> get_area("kamppi").split
    'train'
    >>> sorted(a.name for a in AREAS.values() if a.split == "heldout")
    ['kaisaniemi', 'siltasaari']
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

from creste_lab.sim.scene import AreaStyle

__all__ = ["AreaSpec", "AREAS", "get_area", "area_names", "randomised_style", "STYLE_RANGES"]


@dataclass(frozen=True)
class AreaSpec:
    """One square area of the map: where it is, which split it belongs to and how it looks."""

    name: str
    """Unique name, e.g. ``"kamppi"``."""
    split: str
    """``"train"`` (in-distribution) or ``"heldout"``."""
    centre_lon_deg: float
    """WGS84 longitude of the square's centre (the world frame's origin), degrees."""
    centre_lat_deg: float
    """WGS84 latitude of the square's centre, degrees."""
    size_m: float = 200.0
    """Side of the square, metres (the areas use 160–240 m; tests may use smaller crops)."""
    style: AreaStyle = field(default_factory=AreaStyle)
    """Lighting, sky and palette seed."""

    def __post_init__(self) -> None:
        if not self.name or not self.name.isidentifier():
            raise ValueError(f"AreaSpec.name must be a non-empty identifier, got {self.name!r}")
        if self.split not in ("train", "heldout"):
            raise ValueError(f"AreaSpec.split must be 'train' or 'heldout', got {self.split!r}")
        if not (-180.0 <= self.centre_lon_deg <= 180.0 and -80.0 <= self.centre_lat_deg <= 84.0):
            raise ValueError(
                f"AreaSpec {self.name}: centre ({self.centre_lon_deg}, {self.centre_lat_deg}) "
                "is not a valid UTM-covered lon/lat"
            )
        if not 10.0 <= self.size_m <= 2000.0:
            raise ValueError(f"AreaSpec {self.name}: size_m must be in [10, 2000] m, got {self.size_m}")
        if not isinstance(self.style, AreaStyle):
            raise ValueError(f"AreaSpec {self.name}: style must be an AreaStyle, got {type(self.style).__name__}")


_TRAIN_SKY = (150, 185, 225)


AREAS: Mapping[str, AreaSpec] = MappingProxyType(
    {
        a.name: a
        for a in (
            # --- in-distribution: late-morning sun, clear sky, related palettes ---
            # Kamppi: Narinkkatori square, Kampinkuja footways, dense crossings and street trees.
            AreaSpec("kamppi", "train", 24.9386, 60.1698, 200.0, AreaStyle(
                sun_azimuth_deg=135.0, sun_elevation_deg=45.0, ambient=0.45, sky_rgb=_TRAIN_SKY, palette_seed=1)),
            # Kluuvi: the Aleksanterinkatu pedestrian street, bollards, mapped sidewalks.
            AreaSpec("kluuvi", "train", 24.9458, 60.1705, 200.0, AreaStyle(
                sun_azimuth_deg=150.0, sun_elevation_deg=42.0, ambient=0.45, sky_rgb=_TRAIN_SKY, palette_seed=2)),
            # Esplanadi park: gravel paths, benches, lamps, the Esplanadi roads and their crossings.
            AreaSpec("esplanadi", "train", 24.9484, 60.1676, 200.0, AreaStyle(
                sun_azimuth_deg=120.0, sun_elevation_deg=48.0, ambient=0.47, sky_rgb=_TRAIN_SKY, palette_seed=3)),
            # Kaartinkaupunki: residential blocks, Kasarmitori, many sidewalks, crossings and parked cars.
            AreaSpec("kaartinkaupunki", "train", 24.9498, 60.1654, 200.0, AreaStyle(
                sun_azimuth_deg=140.0, sun_elevation_deg=40.0, ambient=0.43, sky_rgb=_TRAIN_SKY, palette_seed=4)),
            # --- held out: other neighbourhoods, other light, other palettes ---
            # Kaisaniemi: the park north of the railway station, tree-lined gravel paths (low evening sun).
            AreaSpec("kaisaniemi", "heldout", 24.9474, 60.1739, 220.0, AreaStyle(
                sun_azimuth_deg=265.0, sun_elevation_deg=12.0, ambient=0.32, brightness=0.85,
                sky_rgb=(236, 170, 120), palette_seed=101)),
            # Siltasaari: the blocks north of Kaisaniemenlahti towards Hakaniemi (flat overcast light).
            AreaSpec("siltasaari", "heldout", 24.9506, 60.1781, 200.0, AreaStyle(
                sun_azimuth_deg=90.0, sun_elevation_deg=65.0, ambient=0.75, brightness=0.9,
                sky_rgb=(172, 176, 182), palette_seed=202)),
        )
    }
)  # fmt: skip
"""Every area by name."""


def area_names(split: str | None = None) -> list[str]:
    """Names of the areas, optionally only those of one split (``"train"`` or ``"heldout"``)."""
    if split is not None and split not in ("train", "heldout"):
        raise ValueError(f"area_names: split must be 'train', 'heldout' or None, got {split!r}")
    return [n for n, a in AREAS.items() if split is None or a.split == split]


def get_area(name: str) -> AreaSpec:
    """Look an area up by name.

    Raises:
        ValueError: if there is no such area (the message lists the valid names).
    """
    try:
        return AREAS[name]
    except KeyError:
        raise ValueError(f"unknown area {name!r}; valid areas: {', '.join(AREAS)}") from None


STYLE_RANGES: Mapping[str, tuple[float, float]] = MappingProxyType({
    "sun_azimuth_deg": (0.0, 360.0), "sun_elevation_deg": (8.0, 75.0), "ambient": (0.25, 0.85),
    "brightness": (0.75, 1.15),
})  # fmt: skip
"""Uniform ranges of :func:`randomised_style` (daylight from a low evening sun to flat overcast)."""


def randomised_style(seed: int) -> AreaStyle:
    """A random appearance for domain randomisation of training sequences (``creste-lab sim generate --style-seed``).

    Light (sun direction and height, ambient share, exposure) is uniform in :data:`STYLE_RANGES`; the sky is a
    random mix of clear blue, overcast grey and a warm low-sun tone; the palette (per-class colour and texture
    jitter) comes from seed ``10_000 + seed``, never one of the named areas' palette seeds. Only the appearance
    changes: terrain, geometry and the operator's cost of an area are those of its default style.

    Example:
        >>> randomised_style(3) == randomised_style(3), randomised_style(3) == randomised_style(4)
        (True, False)
    """
    import numpy as np

    if seed < 0:
        raise ValueError(f"randomised_style: seed must be >= 0, got {seed}")
    rng = np.random.default_rng([int(seed), 0x57E1E])
    draw = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in STYLE_RANGES.items()}
    mix = rng.dirichlet([1.0, 1.0, 0.6])
    sky = mix @ np.array([_TRAIN_SKY, (172, 176, 182), (236, 170, 120)], dtype=np.float64)
    r, g, b = (int(round(v)) for v in sky)
    return AreaStyle(sky_rgb=(r, g, b), palette_seed=10_000 + int(seed), **draw)
