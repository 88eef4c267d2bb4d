"""The PointOcc variants: one frozen, JSON-serialisable config per named preset.

The config lives in the runtime package because the deployed pipeline (numpy + onnxruntime) needs
the cylindrical partition to preprocess points, and it must not depend on torch. The PyTorch model
(`pointocc.model`) is built from the very same object, checkpoints carry it as JSON, and every ONNX
graph carries it in its metadata.

Axis names follow the paper: a cylindrical partition of (rho, phi, z) = (H, W, D) cells, and three
planes HW = rho x phi (pooled along z), WD = phi x z (pooled along rho), DH = z x rho (pooled along
phi).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

PI = 3.1415926  # the original's literal, not math.pi: cell edges depend on it

#: The 16 nuScenes-lidarseg challenge classes, with 0 = empty (occupancy) or noise (segmentation).
NUSCENES16_CLASSES = (
    "empty",
    "barrier",
    "bicycle",
    "bus",
    "car",
    "construction_vehicle",
    "motorcycle",
    "pedestrian",
    "traffic_cone",
    "trailer",
    "truck",
    "driveable_surface",
    "other_flat",
    "sidewalk",
    "terrain",
    "manmade",
    "vegetation",
)

#: RGB colours of the 16 challenge classes as in the nuScenes devkit's colour map (0 = black).
NUSCENES16_COLOURS = (
    (0, 0, 0),
    (112, 128, 144),
    (220, 20, 60),
    (255, 127, 80),
    (255, 158, 0),
    (233, 150, 70),
    (255, 61, 99),
    (0, 0, 230),
    (47, 79, 79),
    (255, 140, 0),
    (255, 99, 71),
    (0, 207, 191),
    (175, 0, 75),
    (75, 0, 75),
    (112, 180, 60),
    (222, 184, 135),
    (0, 175, 0),
)

#: SemanticKITTI's learning-map classes: 0 = unlabeled (ignored), then the 19 scored classes.
SEMANTICKITTI_CLASSES = (
    "unlabeled", "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist",
    "motorcyclist", "road", "parking", "sidewalk", "other-ground", "building", "fence",
    "vegetation", "trunk", "terrain", "pole", "traffic-sign",
)  # fmt: skip

#: RGB colours of SemanticKITTI's classes as in its official colour map (0 = black).
SEMANTICKITTI_COLOURS = (
    (0, 0, 0), (100, 150, 245), (100, 230, 245), (30, 60, 150), (80, 30, 180), (100, 80, 250),
    (255, 30, 30), (255, 40, 200), (150, 30, 90), (255, 0, 255), (255, 150, 255), (75, 0, 75),
    (175, 0, 75), (255, 200, 0), (255, 120, 50), (0, 175, 0), (135, 60, 0), (150, 240, 80),
    (255, 240, 150), (255, 0, 0),
)  # fmt: skip

PLANES = ("hw", "wd", "dh")
#: For each plane: (kept axis 0, kept axis 1, pooled axis), axes numbered (rho, phi, z) = (0, 1, 2).
PLANE_AXES = {"hw": (0, 1, 2), "wd": (1, 2, 0), "dh": (2, 0, 1)}

#: The pooling semantics of every config: the original's spconv `SparseMaxPool3d` starts each
#: pooled value from 0, on every plane and every window size, so an occupied (cell, group) slot
#: holds max(0, max_i f_i) and an empty slot 0. Serialised with the config (checkpoints, ONNX
#: metadata, manifests); configs written before it was the rule are refused (`from_dict`).
POOLING = "spconv-max-floor0"


class ConfigError(ValueError):
    """A config whose sizes do not fit together; the message says which and how to fix it."""


@dataclass(frozen=True)
class PointOccConfig:
    """Every size of one PointOcc variant.

    Attributes:
        name: preset name, e.g. "occ".
        task: "occ" (semantic occupancy on a fixed voxel grid) or "seg" (per-point labels).
        grid_size: cylindrical partition (rho, phi, z) in cells.
        range_min, range_max: cylindrical range (rho m, phi rad, z m); cell = (max - min) / size.
        point_channels: C, the point-MLP output width and the width of the three planes.
        groups: K, the number of groups along each pooled axis (group size = size // K).
        group_remainder: "drop" (the original): when size % K != 0 the cells beyond K * (size // K)
            along the pooled axis fall into no group and are left out of that plane. The paper's
            segmentation DH plane drops phi cells 352..359 this way. "error" rejects such sizes.
        pooling: the pooling semantics, `POOLING` (the original's: every pooled value is
            max(0, max_i f_i), an empty slot 0); the only value this version computes.
        embed_dims, depths, num_heads, window_size, mlp_ratio, patch_size, drop_path_rate: Swin-T.
        neck_channels: FPN output width (the TPV feature width).
        head_hidden: width of the head's hidden layer.
        num_classes: logits per query (17 = empty/noise + nuScenes-16).
        occ_size: occupancy output grid [x, y, z] in voxels (OpenOccupancy: 512 x 512 x 40).
        occ_range: occupancy grid range (x_min, y_min, z_min, x_max, y_max, z_max), LiDAR frame.
        occ_coarse_ratio: the head answers the grid coarsened by this factor and is trained
            there; logits are then upsampled trilinearly by it. 2 (the paper's) or 1 (the head
            answers the full grid: nano-occ, whose 0.8 m voxels are four times the paper's 0.2 m).
        class_names, class_colours: the class set that travels with the config.
    """

    name: str
    task: str
    grid_size: tuple[int, int, int] = (480, 360, 32)
    range_min: tuple[float, float, float] = (0.0, -PI, -5.0)
    range_max: tuple[float, float, float] = (50.0, PI, 3.0)
    point_channels: int = 128
    groups: int = 8
    group_remainder: str = "drop"
    pooling: str = POOLING
    embed_dims: int = 96
    depths: tuple[int, ...] = (2, 2, 6, 2)
    num_heads: tuple[int, ...] = (3, 6, 12, 24)
    window_size: int = 7
    mlp_ratio: int = 4
    patch_size: int = 4
    drop_path_rate: float = 0.2
    neck_channels: int = 192
    head_hidden: int = 384
    num_classes: int = 17
    occ_size: tuple[int, int, int] = (512, 512, 40)
    occ_range: tuple[float, float, float, float, float, float] = (
        -51.2,
        -51.2,
        -5.0,
        51.2,
        51.2,
        3.0,
    )
    occ_coarse_ratio: int = 2
    class_names: tuple[str, ...] = NUSCENES16_CLASSES
    class_colours: tuple[tuple[int, int, int], ...] = field(default=NUSCENES16_COLOURS)

    def __post_init__(self) -> None:
        self._check()

    # ----------------------------------------------------------------------------------------
    # derived sizes

    @property
    def cell_size(self) -> tuple[float, float, float]:
        """Cell edge per axis: (max - min) / size (the original divides by size, not size - 1)."""
        return tuple(
            (hi - lo) / n for lo, hi, n in zip(self.range_min, self.range_max, self.grid_size)
        )

    def group_size(self, axis: int) -> int:
        """Cells per group along a pooled axis (0 = rho, 1 = phi, 2 = z)."""
        return self.grid_size[axis] // self.groups

    def plane_shape(self, plane: str) -> tuple[int, int]:
        """(U, V) of a plane at partition resolution, e.g. hw -> (rho, phi) = (480, 360)."""
        a, b, _ = PLANE_AXES[plane]
        return self.grid_size[a], self.grid_size[b]

    def tpv_shape(self, plane: str) -> tuple[int, int]:
        """(U, V) of a plane after the neck: the backbone's stage-1 resolution, ceil(size / 2)."""
        u, v = self.plane_shape(plane)
        return (u + 1) // 2, (v + 1) // 2

    def stage_shapes(self, plane: str) -> list[tuple[int, int]]:
        """(U, V) of a plane at every Swin stage: full size, then ceil-halved per merge."""
        shapes = [self.plane_shape(plane)]
        for _ in range(len(self.depths) - 1):
            u, v = shapes[-1]
            shapes.append(((u + 1) // 2, (v + 1) // 2))
        return shapes

    @property
    def stage_dims(self) -> tuple[int, ...]:
        return tuple(self.embed_dims * 2**i for i in range(len(self.depths)))

    @property
    def occ_coarse_size(self) -> tuple[int, int, int]:
        r = self.occ_coarse_ratio
        return tuple(n // r for n in self.occ_size)

    # ----------------------------------------------------------------------------------------
    # checks

    def _check(self) -> None:
        def fail(msg: str) -> None:
            raise ConfigError(f"config {self.name!r}: {msg}")

        if self.task not in ("occ", "seg"):
            fail(f"task must be 'occ' or 'seg', got {self.task!r}")
        if len(self.grid_size) != 3 or min(self.grid_size) < 1:
            fail(f"grid_size must be three positive ints (rho, phi, z), got {self.grid_size}")
        for axis, n in enumerate(self.grid_size):
            if n % 2:
                fail(
                    f"grid_size[{axis}] = {n} is odd; the TPV planes after the neck are half the "
                    "partition and are upsampled x2 back to it, so every size must be even"
                )
        if any(hi <= lo for lo, hi in zip(self.range_min, self.range_max)):
            fail(f"range_max {self.range_max} must exceed range_min {self.range_min} on every axis")
        if self.groups < 1 or self.groups > min(self.grid_size):
            fail(f"groups = {self.groups} must lie in 1..{min(self.grid_size)} (smallest axis)")
        if self.group_remainder not in ("drop", "error"):
            fail(f"group_remainder must be 'drop' or 'error', got {self.group_remainder!r}")
        if self.group_remainder == "error":
            for axis, n in enumerate(self.grid_size):
                if n % self.groups:
                    fail(
                        f"grid_size[{axis}] = {n} is not divisible by groups = {self.groups}; "
                        "choose a divisor or set group_remainder='drop' (the original's rule)"
                    )
        if self.pooling != POOLING:
            fail(f"pooling must be {POOLING!r} (the original's), got {self.pooling!r}")
        if len(self.depths) != len(self.num_heads) or len(self.depths) != 4:
            fail("depths and num_heads need 4 entries (Swin stages 0..3; stages 1..3 are used)")
        for dims, heads in zip(self.stage_dims, self.num_heads):
            if dims % heads:
                fail(f"stage width {dims} is not divisible by its {heads} heads")
        if self.window_size < 2:
            fail(f"window_size must be >= 2, got {self.window_size}")
        if self.num_classes != len(self.class_names) or len(self.class_colours) != self.num_classes:
            fail(
                f"num_classes = {self.num_classes} but {len(self.class_names)} class names and "
                f"{len(self.class_colours)} colours were given"
            )
        if self.occ_coarse_ratio not in (1, 2):
            fail(
                f"occ_coarse_ratio must be 2 (the paper's) or 1 (the head answers the full grid), "
                f"got {self.occ_coarse_ratio}: the training labels and the upsampling exist for "
                "those two"
            )
        if any(n % self.occ_coarse_ratio for n in self.occ_size):
            fail(f"occ_size {self.occ_size} is not divisible by occ_coarse_ratio")

    # ----------------------------------------------------------------------------------------
    # serialisation

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PointOccConfig:
        if not isinstance(data, dict):
            raise ConfigError(f"a config must be a JSON object, got {type(data).__name__}")
        data = _upgrade_pooling(data)
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigError(
                f"unknown config fields {unknown}; this pointocc knows {sorted(known)}. "
                "The config comes from a newer pointocc: upgrade the package."
            )
        kwargs = {}
        for key, value in data.items():
            kwargs[key] = _tuplify(value) if isinstance(value, list) else value
        return cls(**kwargs)

    @classmethod
    def from_json(cls, text: str) -> PointOccConfig:
        return cls.from_dict(json.loads(text))

    def replace(self, **changes: Any) -> PointOccConfig:
        return dataclasses.replace(self, **changes)


class PoolingMismatchError(ConfigError):
    """A config (of a checkpoint or model directory) whose pooling is not the original's."""


def _upgrade_pooling(data: dict[str, Any]) -> dict[str, Any]:
    """Configs before `pooling` carried `pool_zero_floor`, one flag per plane (hw, wd, dh), and
    floored only some planes. All three True is today's function; anything else is refused."""
    if "pool_zero_floor" not in data:
        return data
    data = dict(data)
    floor = [bool(f) for f in data.pop("pool_zero_floor")]
    if "pooling" in data or (len(floor) == 3 and all(floor)):
        return data
    unfloored = [p for p, f in zip(PLANES, floor) if not f]
    raise PoolingMismatchError(
        f"config {data.get('name', '?')!r} was written by a pointocc that pooled the "
        f"{'/'.join(unfloored)} plane(s) without the original's floor at 0 "
        f"(pool_zero_floor = {tuple(floor)}); the original (spconv SparseMaxPool3d) floors every "
        "pooled value at 0 on every plane, so these weights or graphs compute another function. "
        "Re-export model directories from a checkpoint of this version; retrain checkpoints "
        "trained with the old pooling (the authors' own checkpoints load with "
        "PointOcc.load_original and a preset config)."
    )


def _tuplify(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_tuplify(v) for v in value)
    return value


def _occ(name: str, grid: tuple[int, int, int]) -> PointOccConfig:
    return PointOccConfig(
        name=name,
        task="occ",
        grid_size=grid,
        point_channels=128,
        groups=8,
    )


def _nano(name: str, task: str, grid: tuple[int, int, int], groups: int) -> PointOccConfig:
    """A tiny variant: 16-wide Swin with depths 2-2-2-2, C = 32, 32-wide neck, 128x128x16 grid."""
    return PointOccConfig(
        name=name,
        task=task,
        grid_size=grid,
        point_channels=32,
        groups=groups,
        embed_dims=16,
        depths=(2, 2, 2, 2),
        num_heads=(1, 2, 4, 8),
        neck_channels=32,
        head_hidden=64,
        occ_size=(128, 128, 16),
    )


PRESETS: dict[str, PointOccConfig] = {
    # Paper Table 1: OpenOccupancy, key frame + 10 sweeps, C = 128, K = 8 (the released config).
    "occ": _occ("occ", (480, 360, 32)),
    # Paper Fig. 1 / resolution ablation: half and quarter partitions, all else unchanged.
    "occ-s": _occ("occ-s", (240, 180, 16)),
    "occ-t": _occ("occ-t", (120, 90, 8)),
    # Paper Table 2: nuScenes-lidarseg, key frame only, C = 256, K = 16. phi 360 / 16 -> groups
    # of 22 cells, so the DH plane drops phi cells 352..359 (group_remainder="drop").
    "seg": PointOccConfig(
        name="seg",
        task="seg",
        point_channels=256,
        groups=16,
    ),
    # Paper Table 4 (segmentation, TPV resolution): the half and quarter partitions, all else
    # seg's. At (120, 90, 8) seg's K = 16 groups are more than the 8 z cells (a group of 0 cells,
    # which the original's int(size / K) divides by); the paper does not say which K it ran
    # there, so seg-t takes K = 8, the most its z axis holds.
    "seg-s": PointOccConfig(
        name="seg-s", task="seg", grid_size=(240, 180, 16), point_channels=256, groups=16
    ),
    "seg-t": PointOccConfig(
        name="seg-t", task="seg", grid_size=(120, 90, 8), point_channels=256, groups=8
    ),
    # Paper Table 5 (segmentation, spatial group pooling): K = 1 (each plane pools its whole
    # axis) and K = 4 groups, all else seg's (K = 16). K sets the projector's plane MLP input
    # (K x C), so the parameter counts differ from seg's; the state-dict names do not.
    "seg-k1": PointOccConfig(name="seg-k1", task="seg", point_channels=256, groups=1),
    "seg-k4": PointOccConfig(name="seg-k4", task="seg", point_channels=256, groups=4),
    # Tiny variants for CI and CPU training. They keep every code path of the paper configs:
    # a dropped group remainder (seg: phi 44 / 8 -> 5, drops 4 cells),
    # window padding (no size is a multiple of 7) and shift masks (sizes above the window), FPN.
    # nano-occ's partition is as fine per voxel of its 128 x 128 x 16 grid as occ's is per voxel
    # of OpenOccupancy's in rho and z, and twice as fine in phi: 2.0 rho cells, 0.82 phi cells
    # (at 30 m) and 1.0 z cell per voxel edge (occ: 1.9, 0.38, 0.8). Its phi was 96 cells (0.41
    # per voxel, occ's proportion) until 192 measured +3.7 points of held-out mIoU at 10 epochs
    # of synthetic:64 and +2.6 at 30, for about 15% more time a frame; the earlier 64 x 48 x 8
    # had occ-s's proportions and learnt less (docs/performance.md, "Training runs").
    # Its head answers the full grid (occ_coarse_ratio 1): its voxels (0.8 x 0.8 x 0.5 m) are
    # already coarser than occ's coarse grid (0.4 m), and coarsened once more a perfect fit of
    # the training grid scores only 70% geometry IoU on synthetic scenes (a one-voxel road
    # becomes two). occ's x2 upsampling is tested on its own and on a nano-occ at ratio 2.
    # Its decoder is twice nano-seg's (neck 64, head hidden 128): +1.6 points of held-out mIoU at
    # 10 epochs of synthetic:64 and +1.8 at 30 (23.6% against 21.8%), for about 1.5x the
    # training time a frame; twice the z cells (32) measured nothing at 10 epochs.
    "nano-occ": _nano("nano-occ", "occ", (128, 192, 16), groups=4).replace(
        occ_coarse_ratio=1, neck_channels=64, head_hidden=128
    ),
    "nano-seg": _nano("nano-seg", "seg", (64, 44, 16), groups=8),
    # nano-seg with SemanticKITTI's class set (train with semantickitti:PATH).
    "nano-seg-kitti": _nano("nano-seg-kitti", "seg", (64, 44, 16), groups=8).replace(
        num_classes=20, class_names=SEMANTICKITTI_CLASSES, class_colours=SEMANTICKITTI_COLOURS
    ),
}


def get_config(name: str) -> PointOccConfig:
    """Look up a preset by name; the error lists the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown config {name!r}; choose one of {', '.join(PRESETS)}") from None
