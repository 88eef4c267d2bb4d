"""Multi-sweep merging: earlier LiDAR sweeps moved into a key frame's LiDAR frame (numpy only).

The occupancy models take a key frame plus its 10 earlier sweeps stacked in the key frame's
LiDAR frame, each point carrying its time lag. `merge_sweeps` builds that cloud; the training
readers (`pointocc.data.nuscenes`) and the deployed runtime (`SweepBuffer`, fed one sweep at a
time) both call it, so both build the same cloud bit for bit.

Conventions (nuScenes):
    - poses and calibrations: dicts with `translation` [3] (metres) and `rotation` quaternion
      [w, x, y, z], or a rigid float [4, 4] matrix; a calibration (`calibrated_sensor`) maps
      sensor -> ego, an ego pose maps ego -> global;
    - timestamps: integer microseconds; a time lag is key time minus sweep time, in seconds;
    - sweep points: float [N, C >= 4], x, y, z, intensity, ... in the sweep's own LiDAR frame.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

#: A `{translation, rotation}` record or a rigid float [4, 4] matrix (child -> parent frame).
Pose = Mapping[str, Any] | np.ndarray

#: A pose's quaternion may differ from unit norm by this much (nuScenes stores them to ~1e-15;
#: anything further off is another convention or a corrupted record, not rounding).
QUATERNION_NORM_TOLERANCE = 1e-3

#: A [4, 4] pose's rotation block may differ from orthonormal (max |R^T R - I|) by this much.
ORTHONORMAL_TOLERANCE = 1e-5

#: The buffer's default longest time between consecutive sweeps: 10 sweeps at nuScenes' 20 Hz.
DEFAULT_MAX_GAP_S = 0.5


class SweepError(ValueError):
    """A sweep the buffer refuses: the message says what was expected, found, and how to fix."""


# ------------------------------------------------------------------------------------------------
# Rigid transforms


def quaternion_matrix(q: Sequence[float]) -> np.ndarray:
    """Rotation matrix (float64 [3, 3]) of a quaternion [w, x, y, z] (normalised first)."""
    q = np.asarray(q, np.float64)
    if q.shape != (4,):
        raise ValueError(f"a quaternion must be [w, x, y, z], found shape {q.shape}")
    norm = np.linalg.norm(q)
    if norm == 0:
        raise ValueError("a zero quaternion is not a rotation")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_matrix(pose: Pose, inverse: bool = False) -> np.ndarray:
    """Homogeneous float64 [4, 4] of a pose (child -> parent frame).

    Args:
        pose: a `calibrated_sensor` or `ego_pose` record (translation [3], rotation [w, x, y, z]),
            or a float [4, 4] matrix taken as rigid.
        inverse: return the parent -> child transform instead.
    """
    if isinstance(pose, np.ndarray):
        m = np.asarray(pose, np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"a pose matrix must be [4, 4], found shape {m.shape}")
        r, t = m[:3, :3], m[:3, 3]
    else:
        for key in ("translation", "rotation"):
            if key not in pose:
                raise ValueError(
                    f"a pose needs 'translation' and 'rotation', found keys {list(pose)}"
                )
        r = quaternion_matrix(pose["rotation"])
        t = np.asarray(pose["translation"], np.float64).reshape(3)
    m = np.eye(4)
    if inverse:
        m[:3, :3], m[:3, 3] = r.T, -r.T @ t
    else:
        m[:3, :3], m[:3, 3] = r, t
    return m


def check_rigid(pose: Pose, what: str) -> None:
    """Refuse a pose that is not a finite rigid transform (raises SweepError naming `what`)."""
    if isinstance(pose, np.ndarray):
        m = np.asarray(pose, np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise SweepError(f"{what}: expected a finite [4, 4] matrix, found {m.shape}")
        if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
            raise SweepError(f"{what}: a rigid matrix's last row is [0, 0, 0, 1], found {m[3]}")
        r = m[:3, :3]
        error = float(np.abs(r.T @ r - np.eye(3)).max())
        if error > ORTHONORMAL_TOLERANCE or np.linalg.det(r) < 0:
            raise SweepError(
                f"{what}: the rotation block is not a rotation (max |R^T R - I| = {error:.2g}, "
                f"det = {np.linalg.det(r):.3g}); expected orthonormal with det +1 (a rigid "
                "transform, no scale or reflection)"
            )
        return
    if not isinstance(pose, Mapping) or not {"translation", "rotation"} <= set(pose):
        found = sorted(pose) if isinstance(pose, Mapping) else type(pose).__name__
        raise SweepError(
            f"{what}: expected a record with 'translation' [3] and 'rotation' [w, x, y, z] or a "
            f"[4, 4] matrix, found {found}"
        )
    try:
        t = np.asarray(pose["translation"], np.float64)
        q = np.asarray(pose["rotation"], np.float64)
    except (TypeError, ValueError) as e:
        raise SweepError(f"{what}: translation and rotation must be numbers ({e})") from e
    if t.shape != (3,) or q.shape != (4,) or not (np.isfinite(t).all() and np.isfinite(q).all()):
        raise SweepError(
            f"{what}: expected finite translation [3] and rotation [4], found shapes "
            f"{t.shape}, {q.shape}"
        )
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise SweepError(
            f"{what}: rotation {q.tolist()} has norm {norm:.6g}; expected a unit quaternion "
            "[w, x, y, z] (a rigid transform)"
        )


def sweep_to_key_matrix(
    sweep_calib: Pose, sweep_pose: Pose, key_pose: Pose, key_calib: Pose
) -> np.ndarray:
    """float64 [4, 4]: sweep LiDAR -> sweep ego -> global -> key ego -> key LiDAR."""
    return (
        pose_matrix(key_calib, inverse=True)
        @ pose_matrix(key_pose, inverse=True)
        @ pose_matrix(sweep_pose)
        @ pose_matrix(sweep_calib)
    )


def transform_sweep(
    points: np.ndarray, sweep_calib: Pose, sweep_pose: Pose, key_pose: Pose, key_calib: Pose
) -> np.ndarray:
    """Move a sweep's points into the key frame's LiDAR frame.

    Args:
        points: float [N, C >= 3], x, y, z in the sweep's LiDAR frame, then any features.
        sweep_calib: the sweep's `calibrated_sensor` record (LiDAR -> ego).
        sweep_pose: the sweep's `ego_pose` record (ego -> global).
        key_pose: the key frame's `ego_pose` record.
        key_calib: the key frame's `calibrated_sensor` record.

    Returns:
        float32 [N, C], x, y, z in the key frame's LiDAR frame; other columns unchanged.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be [N, C >= 3], found {points.shape}")
    m = sweep_to_key_matrix(sweep_calib, sweep_pose, key_pose, key_calib)
    out = np.array(points, np.float32)
    out[:, :3] = points[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    return out


# ------------------------------------------------------------------------------------------------
# Merging


def time_lag(key_timestamp: int, sweep_timestamp: int) -> float:
    """Key time minus sweep time in seconds, from integer microseconds (subtracted first)."""
    return 1e-6 * (key_timestamp - sweep_timestamp)


@dataclass(frozen=True)
class Sweep:
    """One earlier LiDAR sweep, in its own sensor frame.

    Attributes:
        points: float32 [N, C >= 4], x, y, z, intensity, ... in the sweep's LiDAR frame.
        time_lag: key-frame time minus sweep time, in seconds (>= 0).
        calib: the sweep's `calibrated_sensor` record.
        pose: the sweep's `ego_pose` record.
    """

    points: np.ndarray
    time_lag: float
    calib: Pose
    pose: Pose


def remove_close(points: np.ndarray, radius: float = 1.0) -> np.ndarray:
    """Drop points with |x| < radius and |y| < radius (the devkit's square test, not a circle)."""
    close = (np.abs(points[:, 0]) < radius) & (np.abs(points[:, 1]) < radius)
    return points[~close]


def merge_sweeps(
    key_points: np.ndarray,
    sweeps: Sequence[Sweep],
    *,
    key_calib: Pose,
    key_pose: Pose,
    min_distance: float = 1.0,
) -> np.ndarray:
    """Stack a key frame and its earlier sweeps in the key frame's LiDAR frame.

    Sweep points with |x| < min_distance and |y| < min_distance in their own sensor frame are
    dropped first (as the devkit's multi-sweep loader does); key-frame points are all kept, so
    per-point key-frame labels stay aligned with the first rows.

    Args:
        key_points: float [N0, C >= 4], x, y, z, intensity, ... in the key LiDAR frame.
        sweeps: the earlier sweeps, any order (the output keeps it).
        key_calib: the key frame's `calibrated_sensor` record.
        key_pose: the key frame's `ego_pose` record.
        min_distance: half-side of the square around each sweep's sensor whose points are dropped.

    Returns:
        float32 [N0 + sum(Ni), 5]: x, y, z, intensity, time lag in seconds (0 for key points).
    """
    key_points = np.asarray(key_points)
    if key_points.ndim != 2 or key_points.shape[1] < 4:
        raise ValueError(
            f"key points must be [N, C >= 4] (x, y, z, intensity), found {key_points.shape}"
        )
    parts = [np.concatenate([key_points[:, :4], np.zeros((len(key_points), 1))], 1)]
    for i, sweep in enumerate(sweeps):
        pts = np.asarray(sweep.points)
        if pts.ndim != 2 or pts.shape[1] < 4:
            raise ValueError(f"sweep {i}: points must be [N, C >= 4], found {pts.shape}")
        if sweep.time_lag < 0:
            raise ValueError(f"sweep {i}: time lag must be >= 0 s, found {sweep.time_lag}")
        pts = remove_close(pts[:, :4], min_distance)
        pts = transform_sweep(pts, sweep.calib, sweep.pose, key_pose, key_calib)
        parts.append(np.concatenate([pts, np.full((len(pts), 1), sweep.time_lag)], 1))
    return np.concatenate(parts, 0).astype(np.float32)


# ------------------------------------------------------------------------------------------------
# The streaming buffer


@dataclass(frozen=True)
class StampedSweep:
    """One sweep as the sensor delivers it.

    Attributes:
        points: float32 [N, C >= 4], x, y, z, intensity, ... in the sweep's LiDAR frame.
        timestamp: integer microseconds.
        ego_pose: ego -> global at `timestamp` (record or rigid [4, 4]).
        calib: LiDAR -> ego (record or rigid [4, 4]).
        key: whether an answer is wanted for this sweep (a key frame of a recorded sequence).
        name: an identifier for outputs (a file stem, a sample_data token).
    """

    points: np.ndarray
    timestamp: int
    ego_pose: Pose
    calib: Pose
    key: bool = True
    name: str = ""


def check_timestamp(timestamp: Any) -> int:
    """An integer microsecond timestamp, or SweepError saying what was found."""
    if timestamp is None:
        raise SweepError(
            "sweep timestamp is missing; expected integer microseconds (e.g. nuScenes' "
            "sample_data.timestamp)"
        )
    if isinstance(timestamp, bool) or not isinstance(timestamp, (int, np.integer)):
        raise SweepError(
            f"sweep timestamp must be integer microseconds, found {type(timestamp).__name__} "
            f"{timestamp!r}; convert seconds with int(round(t * 1e6))"
        )
    return int(timestamp)


class SweepBuffer:
    """The last sweeps of a stream, merged on demand for the newest one as the key frame.

    Feed it every sweep in time order with `push`; `merged()` then gives the cloud the training
    reader builds for that key frame: the newest sweep's points followed by up to `sweeps`
    earlier ones, newest first (the order of nuScenes' `prev` chain), through `merge_sweeps`.

    Refused (SweepError; the buffer is left unchanged, so a caller may log and go on):
        - a missing or non-integer timestamp, or one not after the newest held sweep;
        - a pose or calibration that is not a finite rigid transform;
        - points that are not float [N, C >= 4].
    A gap: a sweep more than `max_gap_s` after the newest held one. With on_gap="restart"
    (default) the buffer drops every held sweep and starts over from this one, as a scene starts
    in training (fewer earlier sweeps until the buffer refills); `restarts` counts these. With
    on_gap="error" the sweep is refused with SweepError. Sweeps are never merged across a gap.
    With sweeps=0 nothing is merged and gaps do not matter.

    Memory: at most `sweeps + 1` sweeps (float32 copies of the pushed points) are held.
    """

    def __init__(
        self,
        sweeps: int = 10,
        *,
        max_gap_s: float = DEFAULT_MAX_GAP_S,
        on_gap: str = "restart",
        min_distance: float = 1.0,
    ):
        if isinstance(sweeps, bool) or not isinstance(sweeps, int) or sweeps < 0:
            raise ValueError(f"sweeps must be an int >= 0 (earlier sweeps merged), got {sweeps!r}")
        if not max_gap_s > 0:
            raise ValueError(f"max_gap_s must be > 0 seconds, got {max_gap_s!r}")
        if on_gap not in ("restart", "error"):
            raise ValueError(f"on_gap must be 'restart' or 'error', got {on_gap!r}")
        self.sweeps = sweeps
        self.max_gap_us = int(round(max_gap_s * 1e6))
        self.on_gap = on_gap
        self.min_distance = min_distance
        self.restarts = 0
        self._held: deque[StampedSweep] = deque(maxlen=sweeps + 1)

    def __len__(self) -> int:
        return len(self._held)

    @property
    def key_timestamp(self) -> int | None:
        """The newest sweep's timestamp (the key frame of `merged`), or None when empty."""
        return self._held[-1].timestamp if self._held else None

    def push(self, points: np.ndarray, timestamp: int, ego_pose: Pose, calib: Pose) -> None:
        """Add the newest sweep (points float [N, C >= 4] in its LiDAR frame; see the class)."""
        timestamp = check_timestamp(timestamp)
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] < 4 or not np.issubdtype(points.dtype, np.floating):
            raise SweepError(
                f"sweep points must be float [N, C >= 4] (x, y, z, intensity, ...), found "
                f"{points.dtype} {list(points.shape)}"
            )
        check_rigid(ego_pose, f"sweep at {timestamp} us: ego pose")
        check_rigid(calib, f"sweep at {timestamp} us: LiDAR calibration")
        newest = self.key_timestamp
        if newest is not None and timestamp <= newest:
            raise SweepError(
                f"sweep at {timestamp} us is not after the newest held sweep ({newest} us); "
                "sweeps must arrive in strictly increasing time order (drop or reorder it)"
            )
        if self.sweeps and newest is not None and timestamp - newest > self.max_gap_us:
            gap = 1e-6 * (timestamp - newest)
            if self.on_gap == "error":
                raise SweepError(
                    f"sweep at {timestamp} us comes {gap:.3f} s after the previous one, more "
                    f"than max_gap_s = {1e-6 * self.max_gap_us:g}; call reset() to start over"
                )
            self._held.clear()
            self.restarts += 1
        kept = np.array(points, np.float32)  # a copy: the caller may reuse its array
        self._held.append(StampedSweep(kept, timestamp, ego_pose, calib))

    def reset(self) -> None:
        """Drop every held sweep (the next one starts a new stream)."""
        self._held.clear()

    def earlier(self) -> list[Sweep]:
        """The held sweeps before the newest, newest first, with their lags to the newest."""
        if not self._held:
            raise SweepError("the buffer is empty; push a sweep first")
        key = self._held[-1]
        return [
            Sweep(s.points, time_lag(key.timestamp, s.timestamp), s.calib, s.ego_pose)
            for s in reversed(list(self._held)[:-1])
        ]

    def merged(self) -> np.ndarray:
        """float32 [N0 + sum(Ni), 5]: x, y, z, intensity, time lag (s), in the newest sweep's
        LiDAR frame; the newest sweep's points first, all kept (see `merge_sweeps`).

        With sweeps=0: the newest sweep's points as pushed, float32 [N0, C] (the key-frame-only
        input, ring column kept, as `NuScenesSource(sweeps=0)` reads it).
        """
        earlier = self.earlier()
        key = self._held[-1]
        if self.sweeps == 0:
            return key.points.copy()
        return merge_sweeps(
            key.points,
            earlier,
            key_calib=key.calib,
            key_pose=key.ego_pose,
            min_distance=self.min_distance,
        )
