"""Draw the CREStE pipeline figure used by the README and the concepts notebook.

Run from the repository root::

    python docs/figures/make_pipeline.py            # writes docs/figures/pipeline.svg
    python docs/figures/make_pipeline.py --png      # and pipeline.png beside it

The figure is plain matplotlib boxes and arrows; the SVG is written without a date and with a fixed
hash salt, so re-running the script on the same matplotlib version gives the same file.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

OUT_DIR = Path(__file__).resolve().parent

# (key, x centre, y centre, width, height, title, body lines, face colour); axes units: 0..16 × 0..9.
_RUNTIME = "#dbe9f6"
_TRAIN = "#fbe3c8"
_GLOBAL = "#dcefd8"
BOXES = [
    ("sensors", 1.35, 5.6, 2.2, 1.9, "sensors", ["RGB camera", "LiDAR", "GPS, odometry"], _RUNTIME),
    ("labels", 4.3, 8.0, 3.0, 1.55, "foundation-model labels",
     ["depth · DINOv2 features + PCA", "instances · elevation (BEV)"], _TRAIN),
    ("encoder", 4.3, 5.6, 2.7, 1.9, "BEV encoder", ["RGB-D trunk → depth bins", "lift-splat → BEV decoders",
                                                    "y_bev = [static | dynamic | elev.]"], _RUNTIME),
    ("reward", 7.55, 5.6, 2.5, 1.9, "reward r_φ", ["multi-scale FCN", "one value per BEV cell"], _RUNTIME),
    ("irl", 7.55, 8.0, 2.95, 1.55, "counterfactual MaxEnt IRL",
     ["soft VI: ρ_π vs the expert's ρ_E", "+ operator-rejected paths ρ_S"], _TRAIN),
    ("cost", 10.45, 5.6, 2.3, 1.9, "cost map", ["c = normalised −r_φ", "in [0, 1] per cell"], _RUNTIME),
    ("arcs", 13.3, 5.6, 2.5, 1.9, "local planner", ["31 constant-curvature arcs", "path cost + goal term",
                                                     "→ speed profile"], _RUNTIME),
    ("osm", 7.55, 2.45, 3.1, 1.55, "OpenStreetMap", ["walking graph, A* route", "from GPS start to goal"], _GLOBAL),
    ("subgoals", 11.1, 2.45, 2.9, 1.55, "global planner", ["10 m subgoals along the route", "6 m carrot, ego frame"],
     _GLOBAL),
    ("cmd", 15.35, 5.6, 0.95, 1.2, "(v, ω)", ["command"], "#eeeeee"),
]

# (from, to, from side, to side, dashed, label)
ARROWS = [
    ("sensors", "encoder", "e", "w", False, ""),
    ("sensors", "labels", "n", "w", True, ""),
    ("encoder", "reward", "e", "w", False, "y_bev"),
    ("reward", "cost", "e", "w", False, "r_φ"),
    ("cost", "arcs", "e", "w", False, ""),
    ("arcs", "cmd", "e", "w", False, ""),
    ("labels", "encoder", "s", "n", True, "targets"),
    ("irl", "reward", "s", "n", True, "∇φ"),
    ("osm", "subgoals", "e", "w", False, ""),
    ("subgoals", "arcs", "e", "s", False, "carrot"),
]


def _anchor(box: tuple, side: str) -> tuple[float, float]:
    _, x, y, w, h, *_ = box
    return {"e": (x + w / 2, y), "w": (x - w / 2, y), "n": (x, y + h / 2), "s": (x, y - h / 2)}[side]


def draw(ax) -> None:
    """Draw the boxes, arrows and legend onto ``ax`` (axes units 0..16 × 0..9)."""
    ax.set_xlim(0, 16)
    ax.set_ylim(0.9, 9.0)
    ax.set_axis_off()
    by_key = {b[0]: b for b in BOXES}
    for key, x, y, w, h, title, body, face in BOXES:
        ax.add_patch(FancyBboxPatch((x - w / 2, y - h / 2), w, h, boxstyle="round,pad=0.02,rounding_size=0.15",
                                    fc=face, ec="0.25", lw=1.2))
        n = len(body)
        top = y + h / 2 - 0.36
        ax.text(x, top, title, ha="center", va="center", fontsize=10.5, weight="bold")
        for i, line in enumerate(body):
            ax.text(x, top - 0.42 * (i + 1) - (0.05 if n else 0), line, ha="center", va="center", fontsize=8.6)
    for a, b, sa, sb, dashed, label in ARROWS:
        p, q = _anchor(by_key[a], sa), _anchor(by_key[b], sb)
        if (sa, sb) in (("e", "s"), ("n", "w")):  # an elbow: along the first side's axis, then into the box
            mid = (q[0], p[1]) if sa == "e" else (p[0], q[1])
            ax.plot([p[0], mid[0]], [p[1], mid[1]], color="0.2", lw=1.4, linestyle=(0, (4, 3)) if dashed else "-")
            p = mid
        ax.add_patch(FancyArrowPatch(p, q, arrowstyle="-|>", mutation_scale=14, color="0.2", lw=1.4,
                                     linestyle=(0, (4, 3)) if dashed else "-", shrinkA=0, shrinkB=1))
        if label:
            lx, ly = (p[0] + q[0]) / 2, (p[1] + q[1]) / 2
            dx, dy = (0.12, 0.0) if sa == "s" else (0.0, 0.22)
            ax.text(lx + dx, ly + dy, label, fontsize=8.5, style="italic", ha="left" if sa == "s" else "center",
                    va="center" if sa == "s" else "bottom")
    # Legend: which boxes run on the robot, which only when training, which are the global layer.
    for i, (face, text) in enumerate(((_RUNTIME, "runs on the robot, every frame"),
                                      (_TRAIN, "training only (dashed arrows)"),
                                      (_GLOBAL, "global layer, once per route"))):  # fmt: skip
        x0 = 0.35
        y0 = 3.05 - 0.5 * i
        ax.add_patch(FancyBboxPatch((x0, y0 - 0.15), 0.45, 0.3, boxstyle="round,pad=0.01,rounding_size=0.05",
                                    fc=face, ec="0.25", lw=0.8))
        ax.text(x0 + 0.6, y0, text, fontsize=8.6, va="center")


def main() -> None:
    """Write ``pipeline.svg`` (and ``pipeline.png`` with ``--png``) next to this script."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--png", action="store_true", help="also write a PNG at 150 dpi")
    args = parser.parse_args()
    plt.rcParams["svg.hashsalt"] = "creste_lab-pipeline"
    fig, ax = plt.subplots(figsize=(13.5, 6.4))
    fig.subplots_adjust(0.005, 0.005, 0.995, 0.995)
    draw(ax)
    fig.savefig(OUT_DIR / "pipeline.svg", metadata={"Date": None})
    if args.png:
        fig.savefig(OUT_DIR / "pipeline.png", dpi=150, metadata={"Software": None})
    plt.close(fig)


if __name__ == "__main__":
    main()
