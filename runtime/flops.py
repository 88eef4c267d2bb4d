"""Multiply-accumulates of the deployed graphs on one frame (numpy only).

`pointocc bench` divides them by the measured stage times: the achieved GFLOP/s of each graph,
next to what one large fp32 matrix multiply reaches on the same machine in the same run
(`--peak`). Counted like `pointocc info`: matrix multiplies and convolutions (attention products
included), one multiply-add each; elementwise work, normalisation and gathers are not counted,
except the heads' weighted tap sums, which are their main work. The backbone's count does not
depend on the points and is recorded in the manifest at export.
"""

from __future__ import annotations

from .config import PLANE_AXES, PLANES, PointOccConfig
from .preprocess import PreparedPoints
from .sampling import tap_count


def stage_macs(config: PointOccConfig, backbone: int, prepared: PreparedPoints) -> dict[str, int]:
    """MACs per pipeline stage (projector, backbone, head) of one prepared frame."""
    n = len(prepared.features)
    c, k, h = config.point_channels, config.groups, config.head_hidden
    classes = config.num_classes
    projector = n * (10 * 64 + 64 * 128 + 128 * 256 + 256 * c)
    projector += sum((len(prepared.slots[p].cells) + 1) * (k * c * c + c * c) for p in PLANES)
    if config.task == "occ":
        rho, phi, _ = config.grid_size
        nx, ny, nz = config.occ_coarse_size
        columns = nx * ny
        head = columns * tap_count(rho) * tap_count(phi) * h + columns * nz * (4 * h + h * classes)
    else:
        taps = 0
        for p in PLANES:
            a, b, _ = PLANE_AXES[p]
            taps += tap_count(config.grid_size[a]) * tap_count(config.grid_size[b])
        head = n * (taps * h + h * classes)
    return {"projector": int(projector), "backbone": int(backbone), "head": int(head)}
