"""`pointocc info`: parameters, multiply-accumulates and boundary shapes of a config.

MACs are counted by running the model on the meta device (no memory, no arithmetic) under
torch's FlopCounterMode: matrix multiplies, convolutions and attention products, each
multiply-add counted once. Elementwise work, normalisation, interpolation and sampling are not
counted. The projector is counted as the original runs it: the plane MLPs on every plane cell
(this toolkit runs them on occupied cells only, which is exact and cheaper).
"""

from __future__ import annotations

from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from pointocc_runtime.config import PLANES, PointOccConfig

from .freeze import freeze as frozen
from .freeze import learnable_count
from .model import PointOcc, upsample_tpv

PARTS = {
    "projector": "lidar_tokenizer",
    "backbone": "lidar_backbone",
    "neck": "lidar_neck",
    "head": "tpv_aggregator",
}

#: The paper's LiDAR-segmentation ablation rows (nuScenes val mIoU), by preset and frozen parts.
PAPER_ROWS: dict[tuple[str, tuple[str, ...]], tuple[str, float]] = {
    ("seg", ()): ("the final model: three planes, (480, 360, 32), K 16, ImageNet-1K", 77.9),
    ("seg-s", ()): ("TPV resolution (240, 180, 16)", 75.7),
    ("seg-t", ()): ("TPV resolution (120, 90, 8)", 70.5),
    ("seg-k1", ()): ("group size K 1", 77.3),
    ("seg-k4", ()): ("group size K 4", 77.5),
    ("seg", ("attn",)): ("frozen ATTN (24M learnable)", 76.9),
    ("seg", ("ffn",)): ("frozen FFN (15M learnable)", 75.5),
    ("seg", ("attn", "ffn")): ("frozen ATTN and FFN (7M learnable)", 70.8),
}

#: The backbone-initialisation rows: `seg` trained from each start, by its `--imagenet` option.
INIT_ROWS = (
    ("random", 72.6, ""),
    ("ImageNet-1K", 77.9, " --imagenet swin_tiny_patch4_window7_224.pth"),
    ("ImageNet-21K", 77.4, " --imagenet swin_tiny_patch4_window7_224_22k.pth"),
)


def paper_row(config: PointOccConfig, freeze: tuple[str, ...] = ()) -> dict[str, Any] | None:
    """The paper's ablation row of `config` under `freeze`: {"row", "miou", "data", "train"},
    and for `seg` unfrozen "init": the backbone-initialisation rows, each with its command."""
    found = PAPER_ROWS.get((config.name, freeze))
    if found is None:
        return None
    flags = f" --freeze {','.join(freeze)}" if freeze else ""
    train = (
        f"pointocc train --config {config.name} --data nuscenes:DATAROOT --imagenet "
        f"swin_tiny_patch4_window7_224.pth{flags} --out runs/{config.name}"
    )
    row = {"row": found[0], "miou": found[1], "data": "nuScenes lidarseg val", "train": train}
    if (config.name, freeze) == ("seg", ()):
        base = train.split(" --imagenet ")[0]
        row["init"] = [
            {"row": f"backbone init {name}", "miou": miou, "train": f"{base}{flag} --out runs/seg"}
            for name, miou, flag in INIT_ROWS
        ]
    return row


#: Point counts of a typical nuScenes input: key frame + 10 sweeps (occupancy), key frame (seg).
DEFAULT_POINTS = {"occ": 250_000, "seg": 34_688}


def parameter_counts(model: PointOcc) -> dict[str, int]:
    counts = {
        part: sum(p.numel() for p in getattr(model, attr).parameters())
        for part, attr in PARTS.items()
    }
    return {"total": sum(counts.values()), **counts}


def num_queries(config: PointOccConfig, num_points: int) -> int:
    """Head queries per frame: every point (seg) or every coarse voxel (occ)."""
    if config.task == "seg":
        return num_points
    x, y, z = config.occ_coarse_size
    return x * y * z


def mac_counts(config: PointOccConfig, num_points: int) -> dict[str, int]:
    """Multiply-accumulates per part for one frame of `num_points` points."""
    with torch.device("meta"):
        model = PointOcc(config).eval()
    inputs = [torch.empty(num_points, 10, device="meta")]
    for p in PLANES:
        u, v = config.plane_shape(p)
        inputs += [
            torch.empty(num_points, dtype=torch.long, device="meta"),
            torch.empty(u * v, dtype=torch.long, device="meta"),  # every cell occupied
        ]
    queries = torch.empty(num_queries(config, num_points), 3, device="meta")
    macs: dict[str, int] = {}

    def counted(part: str, fn):
        counter = FlopCounterMode(display=False)
        with counter:
            out = fn()
        macs[part] = counter.get_total_flops() // 2
        return out

    with torch.no_grad():
        planes = counted("projector", lambda: model.project(*inputs))
        feats = counted("backbone", lambda: [model.lidar_backbone(x) for x in planes])
        half = counted("neck", lambda: [model.lidar_neck(f) for f in feats])
        counted("head", lambda: model.head(*upsample_tpv(config, *half), queries))
    return {"total": sum(macs.values()), **macs}


def boundary_shapes(config: PointOccConfig, num_points: int) -> dict[str, list[Any]]:
    """Tensor shapes at every boundary of the faithful model; "M_hw" etc. are occupied cells."""
    n, c, f = num_points, config.point_channels, config.neck_channels
    q = num_queries(config, num_points)
    shapes: dict[str, list[Any]] = {"projector.features": [n, 10]}
    for p in PLANES:
        shapes[f"projector.{p}_slot"] = [n]
        shapes[f"projector.{p}_cells"] = [f"M_{p}"]
    for p in PLANES:
        shapes[f"projector.{p}"] = [1, c, *config.plane_shape(p)]
    for p in PLANES:
        for s, (u, v) in enumerate(config.stage_shapes(p)[1:], start=1):
            shapes[f"backbone.{p}.stage{s}"] = [1, config.stage_dims[s], u, v]
        shapes[f"backbone.{p}.neck"] = [1, f, *config.tpv_shape(p)]
        # the faithful encoder's output, upsampled x2
        shapes[f"backbone.{p}"] = [1, f, *config.plane_shape(p)]
    shapes["head.queries"] = [q, 3]
    shapes["head.logits"] = [q, config.num_classes]
    if config.task == "occ":
        shapes["occupancy.coarse_logits"] = [config.num_classes, *config.occ_coarse_size]
        shapes["occupancy.labels"] = list(config.occ_size)
    else:
        shapes["segmentation.labels"] = [n]
    return shapes


def info(
    config: PointOccConfig, num_points: int | None = None, freeze: tuple[str, ...] = ()
) -> dict[str, Any]:
    """The `pointocc info --json` document: {"config", "params", "macs", "shapes"}, with
    `freeze` (`freeze.parse_freeze`) "learnable": the parameters left to train, and for a row
    of the paper's ablations "paper": `paper_row`."""
    n = num_points or DEFAULT_POINTS[config.task]
    with torch.device("meta"):
        model = PointOcc(config)
    doc = {
        "config": config.to_dict(),
        "params": parameter_counts(model),
        "macs": mac_counts(config, n),
        "shapes": boundary_shapes(config, n),
    }
    if freeze:
        frozen(model, freeze)
        doc["learnable"] = {"freeze": list(freeze), "params": learnable_count(model)}
    row = paper_row(config, freeze)
    if row:
        doc["paper"] = row
    return doc


def format_info(doc: dict[str, Any]) -> str:
    """Human-readable tables of an `info` document."""
    cfg = doc["config"]
    n = doc["shapes"]["projector.features"][0]
    q = doc["shapes"]["head.queries"][0]
    lines = [
        f"config {cfg['name']} ({cfg['task']}): partition {tuple(cfg['grid_size'])} "
        f"(rho, phi, z), C = {cfg['point_channels']}, K = {cfg['groups']}",
        f"counted at N = {n:,} points, Q = {q:,} head queries",
        "",
        f"{'part':<10} {'params':>12} {'GMAC':>10}",
    ]
    for part in ("projector", "backbone", "neck", "head", "total"):
        lines.append(f"{part:<10} {doc['params'][part]:>12,} {doc['macs'][part] / 1e9:>10.2f}")
    if "learnable" in doc:
        parts = ",".join(doc["learnable"]["freeze"])
        lines.append(f"learnable with --freeze {parts}: {doc['learnable']['params']:,}")
    if "paper" in doc:
        row = doc["paper"]
        lines += [
            f"the paper's ablation row: {row['row']}, mIoU {row['miou']} on {row['data']}",
            f"train it: {row['train']}",
        ]
        for init in row.get("init", []):
            lines.append(f"  {init['row']}: mIoU {init['miou']}: {init['train']}")
    lines += ["", "shapes at the graph boundaries:"]
    for name, shape in doc["shapes"].items():
        lines.append(f"  {name:<28} {list(shape)}")
    return "\n".join(lines)
