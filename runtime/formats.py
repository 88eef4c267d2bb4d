"""Result files for other tools (numpy only): PLY point clouds coloured by class, and the
Occ3D-nuScenes submission layout for occupancy.

PLY: binary little-endian, one vertex per point (or occupied voxel centre) with float x, y, z,
uchar red, green, blue and uchar label; CloudCompare, MeshLab and Open3D read it (the label shows
as a scalar field where the viewer keeps extra properties).

Occ3D-nuScenes submission: one `<sample token>.npz` per sample holding one uint8 [200, 200, 16]
array (saved unnamed, so under the key `arr_0`, as the challenge's own baseline writes it),
indexed [x, y, z] over the EGO-frame box [-40, -40, -1, 40, 40, 5.4] m in 0.4 m voxels, values
0 = others, 1..16 = the nuScenes-16 classes, 17 = free.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .io import write_atomic

PLY_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
     ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("label", "u1")]
)  # fmt: skip

OCC3D_SUBMISSION_SHAPE = (200, 200, 16)
OCC3D_FREE = 17


def ply_header(count: int, comment: str | None = None) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0"]
    if comment:
        lines.append(f"comment {' '.join(comment.split())}")
    lines.append(f"element vertex {count}")
    lines += [f"property float {a}" for a in "xyz"]
    lines += [f"property uchar {c}" for c in ("red", "green", "blue", "label")]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def save_ply(
    path: str | Path,
    xyz: np.ndarray,
    labels: np.ndarray,
    colours: Any,
    comment: str | None = None,
) -> int:
    """Write labelled points as a binary PLY, each coloured by its class.

    Args:
        path: the `.ply` file (written to a temporary file, then renamed).
        xyz: float [N, >=3]; the first three columns are written.
        labels: integer [N] class ids 0..len(colours)-1.
        colours: [K, 3] RGB 0..255 per class (a config's class_colours).
        comment: one header comment line (e.g. the model and input).

    Returns:
        The number of vertices written.

    Raises:
        ValueError: mismatched lengths, or a label without a colour.
    """
    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise ValueError(f"cannot write {path.name} as PLY: use a .ply file name")
    xyz, labels = np.asarray(xyz), np.asarray(labels)
    palette = np.asarray(colours, np.uint8)
    if xyz.ndim != 2 or xyz.shape[1] < 3 or labels.shape != (len(xyz),):
        raise ValueError(
            f"PLY needs points [N, >=3] and labels [N]; found {list(xyz.shape)} and "
            f"{list(labels.shape)}"
        )
    if len(labels) and (labels.min() < 0 or labels.max() >= len(palette)):
        raise ValueError(
            f"PLY labels must be 0..{len(palette) - 1} (one colour each), found "
            f"{int(labels.min())}..{int(labels.max())}"
        )
    rows = np.empty(len(xyz), PLY_DTYPE)
    for a, name in enumerate("xyz"):
        rows[name] = xyz[:, a]
    rgb = palette[labels.astype(np.int64)]
    rows["red"], rows["green"], rows["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    rows["label"] = labels

    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            fh.write(ply_header(len(rows), comment))
            fh.write(rows.tobytes())

    write_atomic(path, write)
    return len(rows)


def read_ply(path: str | Path) -> np.ndarray:
    """Read back a PLY written by `save_ply`: a structured array of `PLY_DTYPE` [N]."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{Path(path).name}: not a PLY file (no ply / end_header lines)")
    header = data[:end].decode("ascii").splitlines()
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    return np.frombuffer(data, PLY_DTYPE, count, offset=end + len(b"end_header\n"))


def occupied_voxels(
    grid: np.ndarray, occ_range: Any, ignore: int = 255
) -> tuple[np.ndarray, np.ndarray]:
    """Centres and labels of the occupied voxels of a grid (not 0, not `ignore`).

    Args:
        grid: integer [X, Y, Z] labels over occ_range (x0, y0, z0, x1, y1, z1) metres.

    Returns:
        (float32 [M, 3] centres, uint8 [M] labels), in x-major voxel order.
    """
    grid = np.asarray(grid)
    lo = np.asarray(occ_range[:3], np.float64)
    step = (np.asarray(occ_range[3:], np.float64) - lo) / np.asarray(grid.shape)
    index = np.argwhere((grid != 0) & (grid != ignore))
    centres = (lo + (index + 0.5) * step).astype(np.float32)
    return centres, grid[tuple(index.T)].astype(np.uint8)


def check_occ3d_submission(semantics: np.ndarray) -> np.ndarray:
    """An Occ3D submission grid as uint8 [200, 200, 16] with values 0..17.

    Raises:
        ValueError: another shape, a non-integer dtype, or a value above 17.
    """
    semantics = np.asarray(semantics)
    if semantics.shape != OCC3D_SUBMISSION_SHAPE:
        raise ValueError(
            f"an Occ3D-nuScenes submission grid is {list(OCC3D_SUBMISSION_SHAPE)} [x, y, z], "
            f"found {list(semantics.shape)}; resample the prediction onto the Occ3D voxels first"
        )
    if not np.issubdtype(semantics.dtype, np.integer):
        raise ValueError(f"Occ3D semantics must be integer class ids, found {semantics.dtype}")
    if semantics.min() < 0 or semantics.max() > OCC3D_FREE:
        raise ValueError(
            f"Occ3D semantics must be 0..17 (0 others, 1..16 classes, 17 free), found "
            f"{int(semantics.min())}..{int(semantics.max())}"
        )
    return semantics.astype(np.uint8)


def save_occ3d_submission(folder: str | Path, sample_token: str, semantics: np.ndarray) -> Path:
    """Write one sample of an Occ3D-nuScenes submission: `<folder>/<sample_token>.npz`.

    Args:
        folder: the submission folder (must exist).
        sample_token: the nuScenes sample token (32 hex characters).
        semantics: uint8 [200, 200, 16], 0..17 (`check_occ3d_submission`).
    """
    token = str(sample_token)
    if len(token) != 32 or any(c not in "0123456789abcdef" for c in token):
        raise ValueError(f"a nuScenes sample token is 32 lowercase hex characters, found {token!r}")
    grid = check_occ3d_submission(semantics)
    path = Path(folder) / f"{token}.npz"
    write_atomic(path, lambda tmp: np.savez_compressed(tmp, grid))
    return path
