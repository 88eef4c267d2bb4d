"""PNG pictures of predictions: the numpy panels of `pointocc.paint*` laid out with matplotlib,
with the class colours in a legend and a label on each scale bar.

    occupancy:     from above (the class of the highest occupied voxel per column) and in
                   perspective; with ground truth: prediction, ground truth and the error map
                   from above, and both in perspective with one camera.
    segmentation:  the points from above and as a range image; with ground truth: prediction,
                   ground truth and the error map, in both views.

matplotlib is imported only here, when a picture is drawn (`pip install 'pointocc[plot]'`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pointocc_runtime.config import PointOccConfig
from pointocc_runtime.io import write_atomic

from .paint import (
    EGO,
    ERRORS,
    IGNORE,
    UNOBSERVED,
    ScaleBar,
    check_labels,
    class_palette,
    classes_present,
    error_palette,
    paint_bev,
    paint_bev_errors,
    point_palette,
)
from .paint3d import grid_camera, occupied_z_range, paint_voxels
from .paint_points import paint_points_top, paint_range, point_errors, points_view

#: Figure width in inches (at `DPI`, pixels = inches x DPI).
WIDTH_IN = 16.0
DPI = 100
#: The tallest a row of panels is drawn, inches (a single square panel is not drawn full width).
MAX_ROW_IN = 7.5
#: Range images are stretched to at least this many rows so that their rings can be told apart.
RANGE_MIN_ROWS = 128


def require_matplotlib():
    """matplotlib's Figure class, or a one-line error naming the extra that installs it."""
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise RuntimeError(
            "drawing pictures needs matplotlib, which is not installed: "
            "pip install 'pointocc[plot]'"
        ) from None
    return Figure


@dataclass
class Panel:
    """One picture of a figure: its title, uint8 [H, W, 3] pixels, an optional scale bar."""

    title: str
    image: np.ndarray
    bar: ScaleBar | None = None


@dataclass
class Layout:
    """Rows of panels and the legend: (label, RGB) entries."""

    rows: list[list[Panel]]
    legend: list[tuple[str, tuple[int, int, int]]] = field(default_factory=list)

    def panel(self, title: str) -> Panel:
        """The panel of that title (for tests and callers that want the pixels)."""
        for row in self.rows:
            for p in row:
                if p.title == title:
                    return p
        raise KeyError(f"no panel {title!r}; panels: {[p.title for r in self.rows for p in r]}")


def legend_entries(
    config: PointOccConfig,
    present: list[int],
    unobserved: str | None = None,
    errors: int = 0,
    ego: bool = True,
) -> list[tuple[str, tuple[int, int, int]]]:
    """The legend: every class present, then the grey of unscored ground truth, the first
    `errors` error colours (2 for points: correct, wrong class; 4 for voxels), and the ego
    vehicle, each where asked for."""
    entries = [(config.class_names[c], tuple(config.class_colours[c])) for c in present]
    if unobserved:
        entries.append((unobserved, UNOBSERVED))
    entries += [(name, colour) for name, colour in ERRORS[:errors]]
    if ego:
        entries.append(("ego vehicle", EGO))
    return entries


def occupancy_layout(
    pred: np.ndarray | None, config: PointOccConfig, gt: np.ndarray | None = None
) -> Layout:
    """The panels of an occupancy picture.

    Args:
        pred: uint8 [X, Y, Z] predicted labels (config.occ_size), or None to draw `gt` alone.
        config: the classes, colours and grid range.
        gt: uint8 [X, Y, Z] ground truth (255 = ignored), or None.
    """
    if pred is None and gt is None:
        raise ValueError("nothing to draw: give a prediction, ground truth, or both")
    size = config.occ_size
    pred = None if pred is None else check_labels(pred, config, size, "prediction")
    gt = None if gt is None else check_labels(gt, config, size, "ground truth")
    camera = grid_camera(config, z_range=occupied_z_range(config, pred, gt))
    top, side = [], []
    for name, grid in (("prediction", pred), ("ground truth", gt)):
        if grid is not None:
            image, _, bar = paint_bev(grid, config)
            top.append(Panel(f"{name}, from above", image, bar))
            side.append(Panel(f"{name}, perspective", paint_voxels(grid, config, camera)))
    if pred is not None and gt is not None:
        image, _, bar = paint_bev_errors(pred, gt, config)
        top.append(Panel("errors, from above", image, bar))
    unobserved = "unobserved (not scored)" if gt is not None and (gt == IGNORE).any() else None
    errors = 4 if pred is not None and gt is not None else 0
    legend = legend_entries(config, classes_present(config, pred, gt), unobserved, errors)
    return Layout([top, side] if len(top) > 1 else [top + side], legend)


def _tall(image: np.ndarray) -> np.ndarray:
    """A range image with its rows repeated up to `RANGE_MIN_ROWS`."""
    k = max(1, -(-RANGE_MIN_ROWS // image.shape[0]))
    return np.repeat(image, k, axis=0)


def segmentation_layout(
    points: np.ndarray,
    pred: np.ndarray | None,
    config: PointOccConfig,
    gt: np.ndarray | None = None,
) -> Layout:
    """The panels of a segmentation picture.

    Args:
        points: float [N, >=3] the points that were labelled (a fifth column of ring indices
            gives the range image one row per ring).
        pred: uint8 [N] predicted labels, or None to draw `gt` alone.
        config: the classes and colours; its rho range sets the extent seen from above.
        gt: uint8 [N] ground truth (0 = unlabelled, not scored), or None.
    """
    if pred is None and gt is None:
        raise ValueError("nothing to draw: give a prediction, ground truth, or both")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be [N, >=3] (x, y, z, ...), found {list(points.shape)}")
    n = len(points)
    pred = None if pred is None else check_labels(pred, config, (n,), "prediction")
    gt = None if gt is None else check_labels(gt, config, (n,), "ground truth")
    view = points_view(float(config.range_max[0]))
    palette = point_palette(config)
    top, ranges = [], []
    for name, labels in (("prediction", pred), ("ground truth", gt)):
        if labels is not None:
            image, bar = paint_points_top(points, labels, palette, view)
            top.append(Panel(f"{name}, from above", image, bar))
            ranges.append(
                [Panel(f"{name}, range image", _tall(paint_range(points, labels, palette)))]
            )
    if pred is not None and gt is not None:
        codes = point_errors(pred, gt)
        errors = error_palette()
        errors[0] = UNOBSERVED  # unlabelled points are drawn, not scored
        image, bar = paint_points_top(points, codes, errors, view)
        top.append(Panel("errors, from above", image, bar))
        ranges.append([Panel("errors, range image", _tall(paint_range(points, codes, errors)))])
    unobserved = "unlabelled (not scored)" if gt is not None and (gt == 0).any() else None
    errors = 2 if pred is not None and gt is not None else 0
    legend = legend_entries(config, classes_present(config, pred, gt), unobserved, errors)
    return Layout([top, *ranges], legend)


def compose(layout: Layout, title: str | None = None):
    """A matplotlib Figure of the layout: each row's panels at one height, titles, scale-bar
    labels, and the legend below."""
    Figure = require_matplotlib()
    from matplotlib.patches import Patch

    gap, title_in = 0.04, 0.35  # between panels (fraction of a panel), above each row (inches)
    aspects = [[p.image.shape[1] / p.image.shape[0] for p in row] for row in layout.rows]
    heights = [min(WIDTH_IN / (sum(a) * (1 + gap)), MAX_ROW_IN) for a in aspects]
    rows_in = [h + title_in for h in heights]
    head_in = 0.45 if title else 0.0
    fig = Figure(figsize=(WIDTH_IN, sum(rows_in) + head_in), dpi=DPI)
    ratios = ([head_in] if title else []) + rows_in
    subfigs = fig.subfigures(len(ratios), 1, height_ratios=ratios, squeeze=False)[:, 0]
    if title:
        subfigs[0].text(0.5, 0.5, title, ha="center", va="center", fontsize=13)
        subfigs = subfigs[1:]
    for sub, row, widths, h in zip(subfigs, layout.rows, aspects, heights):
        grid = {"wspace": gap, "left": 0.0, "right": 1.0, "bottom": 0.0, "top": h / (h + title_in)}
        axes = sub.subplots(1, len(row), width_ratios=widths, squeeze=False, gridspec_kw=grid)[0]
        for ax, panel in zip(axes, row):
            ax.imshow(panel.image, interpolation="nearest")
            ax.set_title(panel.title, fontsize=11)
            ax.set_axis_off()
            if panel.bar is not None:
                b = panel.bar
                ax.text((b.col0 + b.col1) / 2, b.row - 2, b.label, ha="center", va="bottom",
                        fontsize=9)  # fmt: skip
    if layout.legend:
        handles = [
            Patch(facecolor=np.array(rgb) / 255, edgecolor="0.3", label=label)
            for label, rgb in layout.legend
        ]
        fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.0),
                   ncol=min(6, len(handles)), frameon=False, fontsize=10)  # fmt: skip
    return fig


def save_png(fig, path: str | Path) -> Path:
    """Write the figure as a PNG, atomically (temporary file, then rename)."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"cannot draw into {path.name}: pictures are written as .png files")
    write_atomic(path, lambda tmp: fig.savefig(tmp, format="png", bbox_inches="tight"))
    return path


def render(
    path: str | Path,
    config: PointOccConfig,
    pred: np.ndarray | None,
    gt: np.ndarray | None = None,
    points: np.ndarray | None = None,
    title: str | None = None,
) -> dict[str, Any]:
    """Draw a prediction (and its ground truth) of the config's task into a PNG.

    Args:
        path: the .png file to write.
        config: the model's config (task, classes, colours, grid).
        pred: labels: uint8 [X, Y, Z] (occupancy) or [N] (segmentation); None: `gt` alone.
        gt: ground truth of the same shape, or None.
        points: float [N, >=3], needed for segmentation.
        title: the figure's title.

    Returns:
        {"png", "panels", "legend"}: what was drawn.
    """
    if config.task == "occ":
        layout = occupancy_layout(pred, config, gt)
    else:
        if points is None:
            raise ValueError("a segmentation picture needs the points the labels belong to")
        layout = segmentation_layout(points, pred, config, gt)
    save_png(compose(layout, title), path)
    return {
        "png": str(path),
        "panels": [p.title for row in layout.rows for p in row],
        "legend": [label for label, _ in layout.legend],
    }


__all__ = [
    "Layout",
    "Panel",
    "class_palette",
    "compose",
    "legend_entries",
    "occupancy_layout",
    "render",
    "require_matplotlib",
    "save_png",
    "segmentation_layout",
]
