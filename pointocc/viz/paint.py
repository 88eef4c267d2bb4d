"""Pictures of predictions as numpy RGB arrays: occupancy from above and in perspective, points
from above and as a range image, and error maps against ground truth.

Every painter returns uint8 [H, W, 3] (or the per-pixel codes it colours), so a picture can be
checked pixel by pixel; `pointocc.render` lays them out with a legend and writes the PNG.

Orientation: the bird's-eye views put +x to the right and +y up (the nuScenes LIDAR_TOP frame
has x to the right and y forward, so the vehicle faces up). The perspective camera looks at the
grid from behind (-y) and above, so its picture is the bird's-eye view tilted away.

Codes: occupancy labels are 0 = empty, 1..K-1 classes, 255 = ignored (unobserved in the ground
truth); point labels are 1..K-1 with 0 = noise / unlabelled.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pointocc_runtime.config import PointOccConfig

IGNORE = 255
BACKGROUND = (255, 255, 255)
#: Ground-truth voxels or points that are not scored (255 in a grid, 0 for points).
UNOBSERVED = (214, 214, 224)
EGO = (0, 0, 0)
SCALE_BAR = (0, 0, 0)

#: Error codes and their colours (code 0: nothing to compare, drawn as background).
ERRORS = (
    ("correct", (160, 160, 160)),
    ("wrong class", (215, 25, 28)),
    ("missed", (44, 123, 220)),
    ("false positive", (253, 174, 30)),
)
CORRECT, WRONG, MISSED, FALSE_POSITIVE = 1, 2, 3, 4

#: Brightness of a voxel seen by its top face, its -y (front) face, its side (x) face.
SHADES = (1.0, 0.78, 0.62)

#: The ego vehicle's footprint drawn in the bird's-eye view, metres along (x, y).
EGO_SIZE = (1.8, 4.0)


# ---------------------------------------------------------------------------------------------
# colours


def class_palette(config: PointOccConfig) -> np.ndarray:
    """uint8 [256, 3]: the config's class colours at 1..K-1, background at 0 and above K-1,
    `UNOBSERVED` at 255 (ignored ground truth)."""
    pal = np.tile(np.array(BACKGROUND, np.uint8), (256, 1))
    pal[1 : config.num_classes] = np.array(config.class_colours[1:], np.uint8)
    pal[IGNORE] = UNOBSERVED
    return pal


def point_palette(config: PointOccConfig) -> np.ndarray:
    """The class palette for points: 0 (noise / unlabelled) is drawn `UNOBSERVED`."""
    pal = class_palette(config)
    pal[0] = UNOBSERVED
    return pal


def error_palette() -> np.ndarray:
    """uint8 [256, 3]: background at 0, the colours of `ERRORS` at 1..4, `UNOBSERVED` at 255."""
    pal = np.tile(np.array(BACKGROUND, np.uint8), (256, 1))
    pal[IGNORE] = UNOBSERVED
    for code, (_, colour) in enumerate(ERRORS, start=1):
        pal[code] = colour
    return pal


def colourise(codes: np.ndarray, palette: np.ndarray) -> np.ndarray:
    """uint8 [..., 3]: palette[codes] (codes uint8)."""
    return palette[codes]


def classes_present(config: PointOccConfig, *labels: np.ndarray | None) -> list[int]:
    """The class ids 1..K-1 found in any of the label arrays, ascending."""
    found = np.zeros(256, bool)
    for array in labels:
        if array is not None:
            found[np.unique(np.asarray(array, np.uint8))] = True
    return [c for c in range(1, config.num_classes) if found[c]]


def check_labels(labels: np.ndarray, config: PointOccConfig, shape: Sequence[int], what: str):
    """Labels as uint8 of `shape`, with values among 0..K-1 and 255.

    Raises:
        ValueError: another shape, a non-integer dtype or a value out of range.
    """
    labels = np.asarray(labels)
    if tuple(labels.shape) != tuple(shape):
        raise ValueError(
            f"{what}: expected shape {list(shape)} for config {config.name!r}, found "
            f"{list(labels.shape)}"
        )
    if not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"{what}: expected integer class ids, found {labels.dtype}")
    if labels.size:
        bad = (labels < 0) | ((labels >= config.num_classes) & (labels != IGNORE))
        if bad.any():
            raise ValueError(
                f"{what}: class ids must be 0..{config.num_classes - 1} (or 255 = ignore), found "
                f"{int(labels[bad].reshape(-1)[0])} in {int(bad.sum()):,} entries"
            )
    return labels.astype(np.uint8, copy=False)


# ---------------------------------------------------------------------------------------------
# occupancy from above


def _occupied(grid: np.ndarray) -> np.ndarray:
    return (grid != 0) & (grid != IGNORE)


def top_classes(grid: np.ndarray) -> np.ndarray:
    """Per column, the class of the highest occupied voxel, as a picture.

    Args:
        grid: uint8 [X, Y, Z] labels.

    Returns:
        uint8 [Y, X] indexed [row, column] = [Y - 1 - y, x]: 0 where the column is empty, 255
        where it holds only ignored voxels.
    """
    occ = _occupied(grid)
    z = grid.shape[2] - 1 - np.argmax(occ[:, :, ::-1], axis=2)
    top = np.take_along_axis(grid, z[:, :, None], axis=2)[:, :, 0]
    top = np.where(occ.any(axis=2), top, 0)
    top = np.where((top == 0) & (grid == IGNORE).any(axis=2), IGNORE, top)
    return np.ascontiguousarray(top.T[::-1]).astype(np.uint8)


def occupancy_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per column, the worst disagreement between a prediction and its ground truth.

    Voxels where the ground truth is 255 are not compared. A column is `WRONG` if a voxel is
    occupied in both with different classes, else `MISSED` if the ground truth has a voxel that
    the prediction leaves empty, else `FALSE_POSITIVE` if the prediction fills an empty voxel,
    else `CORRECT` if anything compared is occupied, else 255 if no voxel of the column is
    scored, else 0.

    Args:
        pred, gt: uint8 [X, Y, Z] labels.

    Returns:
        uint8 [Y, X] error codes, oriented as `top_classes`.
    """
    scored = gt != IGNORE
    p, g = _occupied(pred) & scored, _occupied(gt)
    wrong = (p & g & (pred != gt)).any(axis=2)
    missed = (g & ~p).any(axis=2)
    false_pos = (p & ~g).any(axis=2)
    seen = (p | g).any(axis=2)
    unscored = ~scored.any(axis=2)
    codes = np.select(
        [wrong, missed, false_pos, seen, unscored],
        [WRONG, MISSED, FALSE_POSITIVE, CORRECT, IGNORE],
        0,
    ).astype(np.uint8)
    return np.ascontiguousarray(codes.T[::-1])


@dataclass(frozen=True)
class TopView:
    """The bird's-eye frame of a picture: `scale` pixels per cell of a grid over `extent`.

    Attributes:
        extent: (x_min, y_min, x_max, y_max) metres covered by the picture.
        metres_per_pixel: the edge of one pixel.
        shape: (rows, columns) of the picture.
    """

    extent: tuple[float, float, float, float]
    metres_per_pixel: float
    shape: tuple[int, int]

    def pixel(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(row, column) of metric points, int64 (may fall outside the picture)."""
        x0, _, _, y1 = self.extent
        col = np.floor((np.asarray(x) - x0) / self.metres_per_pixel).astype(np.int64)
        row = np.floor((y1 - np.asarray(y)) / self.metres_per_pixel).astype(np.int64)
        return row, col


def grid_view(config: PointOccConfig, scale: int) -> TopView:
    """The bird's-eye frame of the config's occupancy grid drawn `scale` pixels per voxel."""
    x0, y0, _, x1, y1, _ = config.occ_range
    sx, sy, _ = config.occ_size
    return TopView((x0, y0, x1, y1), (x1 - x0) / sx / scale, (sy * scale, sx * scale))


def upscale(image: np.ndarray, scale: int) -> np.ndarray:
    """Nearest-neighbour enlargement by an integer factor along both picture axes."""
    if scale == 1:
        return image
    return np.repeat(np.repeat(image, scale, axis=0), scale, axis=1)


def bev_scale(config: PointOccConfig, min_pixels: int = 512) -> int:
    """Pixels per voxel so that the bird's-eye view is at least `min_pixels` wide."""
    return max(1, math.ceil(min_pixels / config.occ_size[0]))


def paint_ego(image: np.ndarray, view: TopView, colour=EGO) -> None:
    """Fill the ego vehicle's footprint (`EGO_SIZE`, centred on the sensor) in place."""
    half_x, half_y = EGO_SIZE[0] / 2, EGO_SIZE[1] / 2
    r0, c0 = view.pixel(-half_x, half_y)
    r1, c1 = view.pixel(half_x, -half_y)
    rows, cols = view.shape
    image[max(r0, 0) : min(r1 + 1, rows), max(c0, 0) : min(c1 + 1, cols)] = colour


def nice_length(span: float, fraction: float = 0.15) -> float:
    """A round length (1, 2 or 5 x 10^k metres) near `fraction` of `span` metres."""
    target = span * fraction
    exp = math.floor(math.log10(target))
    for mult in (5, 2, 1):
        if mult * 10**exp <= target:
            return float(mult * 10**exp)
    return float(10**exp)


@dataclass(frozen=True)
class ScaleBar:
    """A metric scale bar painted into a picture: its length and where it lies (pixels)."""

    metres: float
    row: int
    col0: int
    col1: int  # exclusive

    @property
    def label(self) -> str:
        return f"{self.metres:g} m"


def paint_scale_bar(image: np.ndarray, view: TopView, colour=SCALE_BAR) -> ScaleBar:
    """Paint a bar of a round length near the bottom-left corner, in place.

    The bar spans exactly round(metres / metres_per_pixel) columns, `thickness` rows.
    """
    rows, cols = view.shape
    x0, _, x1, _ = view.extent
    metres = nice_length(x1 - x0)
    length = round(metres / view.metres_per_pixel)
    margin = max(4, cols // 40)
    thickness = max(3, rows // 120)
    row = rows - margin - thickness
    pad = max(2, thickness)
    # a white backing behind the bar and the label written above it
    image[
        max(row - 6 * thickness, 0) : row + thickness + pad, margin - pad : margin + length + pad
    ] = BACKGROUND
    image[row : row + thickness, margin : margin + length] = colour
    return ScaleBar(metres, row, margin, margin + length)


def paint_bev(
    grid: np.ndarray, config: PointOccConfig, scale: int | None = None
) -> tuple[np.ndarray, TopView, ScaleBar]:
    """The bird's-eye view of an occupancy grid: top classes, the ego vehicle and a scale bar.

    Args:
        grid: uint8 [X, Y, Z] labels (config.occ_size).
        scale: pixels per voxel (default `bev_scale`).

    Returns:
        (uint8 [Y * scale, X * scale, 3], its frame, the scale bar).
    """
    scale = scale or bev_scale(config)
    view = grid_view(config, scale)
    image = upscale(colourise(top_classes(grid), class_palette(config)), scale).copy()
    paint_ego(image, view)
    return image, view, paint_scale_bar(image, view)


def paint_bev_errors(
    pred: np.ndarray, gt: np.ndarray, config: PointOccConfig, scale: int | None = None
) -> tuple[np.ndarray, TopView, ScaleBar]:
    """`occupancy_errors` coloured with `error_palette`, with the ego vehicle and a scale bar."""
    scale = scale or bev_scale(config)
    view = grid_view(config, scale)
    image = upscale(colourise(occupancy_errors(pred, gt), error_palette()), scale).copy()
    paint_ego(image, view)
    return image, view, paint_scale_bar(image, view)
