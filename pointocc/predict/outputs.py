"""One frame's prediction files, and the identities that say whether they are still valid.

Per frame, under the run's folder (names from the frame's name, e.g. a nuScenes LiDAR token):

    seg:  <name>_lidarseg.bin   uint8 [N], one label per input point (1..16; 0 where the
                                pipeline dropped the point): the nuScenes-lidarseg submission file
    occ:  <name>_occupancy.npz  `labels` uint8 (X, Y, Z), the dense grid (0 = empty); for a head
                                coarsened by r > 1 also `coarse` uint8 (X/r, Y/r, Z/r), the argmax
                                of its logits (what the training-grid metric scores)

Each file is written to a temporary name and renamed, so a folder holds only whole outputs; a
run that is stopped leaves at most temporary files, which the next run removes
(`remove_partial`).
"""

from __future__ import annotations

import hashlib
import io
import re
import zipfile
from pathlib import Path

import numpy as np

from pointocc_runtime.io import save_labels, write_atomic
from pointocc_runtime.model_dir import sha256_file

#: The file suffix of each task's output.
SUFFIX = {"seg": "_lidarseg.bin", "occ": "_occupancy.npz"}
#: Temporary files of an interrupted write (`write_atomic`'s ".<name>.<random><suffix>").
_PARTIAL = re.compile(r"^\..+(_lidarseg\.bin|_occupancy\.npz|manifest\.jsonl)\..+$")
_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]")


class PredictionError(ValueError):
    """Predictions that cannot be written or read; the message says what was expected."""


def output_name(frame_name: str, task: str) -> str:
    """The file name of a frame's prediction; characters other than letters, digits and
    `._+-` (a path separator in a SemanticKITTI name, say) become `-`."""
    safe = _UNSAFE.sub("-", frame_name)
    if not safe.strip("."):
        raise PredictionError(f"a frame named {frame_name!r} cannot name a file")
    return safe + SUFFIX[task]


def input_identity(points: np.ndarray) -> str:
    """sha256 of a frame's points (dtype, shape and bytes): a changed input changes it."""
    points = np.ascontiguousarray(points)
    digest = hashlib.sha256(f"{points.dtype.str}{points.shape}".encode())
    digest.update(points.data)
    return digest.hexdigest()


def write_prediction(
    folder: Path, name: str, task: str, labels: np.ndarray, coarse: np.ndarray | None = None
) -> dict:
    """Write one frame's prediction; returns its manifest record {"file", "sha256"}."""
    path = folder / output_name(name, task)
    if task == "seg":
        save_labels(path, np.asarray(labels, np.uint8))
    else:
        extra = {} if coarse is None else {"coarse": np.asarray(coarse, np.uint8)}
        write_atomic(path, lambda tmp: _save_grid(tmp, labels, extra))
    return {"file": path.name, "sha256": sha256_file(path)}


def _save_grid(tmp: str, labels: np.ndarray, extra: dict) -> None:
    """A compressed .npz (np.load reads it) whose bytes depend on the arrays only: numpy's own
    writer stamps each member with the time of writing."""
    arrays = {"labels": np.asarray(labels, np.uint8), **extra}
    with zipfile.ZipFile(tmp, "w") as archive:
        for key, array in arrays.items():
            member = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            member.compress_type = zipfile.ZIP_DEFLATED
            buffer = io.BytesIO()
            np.save(buffer, array)
            archive.writestr(member, buffer.getvalue())


def output_valid(folder: Path, record: dict) -> bool:
    """The recorded file exists and still has its recorded sha256."""
    path = folder / record["file"]
    return path.is_file() and sha256_file(path) == record["sha256"]


def read_prediction(folder: Path, record: dict, task: str):
    """A frame's prediction: uint8 labels [N] (seg), or (labels (X, Y, Z), coarse argmax or
    None) (occ). Checks the file against its recorded sha256."""
    path = folder / record["file"]
    if not path.is_file():
        raise PredictionError(
            f"{path} is listed in the manifest but missing: rerun the "
            "same `pointocc predict` to write it again"
        )
    if sha256_file(path) != record["sha256"]:
        raise PredictionError(
            f"{path} does not match its sha256 in the manifest (changed after "
            "it was written): rerun the same `pointocc predict` to redo it"
        )
    if task == "seg":
        return np.fromfile(path, np.uint8)
    with np.load(path) as z:
        return z["labels"], (z["coarse"] if "coarse" in z.files else None)


def remove_partial(folder: Path) -> int:
    """Delete the temporary files interrupted writes left in `folder`; returns how many."""
    count = 0
    for path in folder.iterdir():
        if _PARTIAL.match(path.name) and path.is_file():
            path.unlink(missing_ok=True)
            count += 1
    return count
