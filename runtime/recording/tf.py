"""A transform tree from a recording's /tf and /tf_static (or an odometry topic), looked up at
any stamp: each dynamic edge interpolated (linear translation, slerp rotation) and the edges
chained from the fixed frame down to the cloud's frame. numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..sweeps import pose_matrix


@dataclass(frozen=True)
class Transform:
    """One edge of the tree at one stamp: maps points of `child` into `parent`.

    Attributes:
        parent, child: frame ids (no leading '/').
        stamp_ns: integer nanoseconds.
        translation: (x, y, z) metres.
        rotation: unit quaternion (w, x, y, z), the order the sweep buffer uses.
    """

    parent: str
    child: str
    stamp_ns: int
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]


class PoseError(ValueError):
    """A pose that the recording cannot give: an unknown frame, a stamp outside the recorded
    poses, or a gap in them. The message names the frames and stamps and says how to fix it."""


#: The identity as a pose record (a cloud already in the base frame has this calibration).
IDENTITY = {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}

#: Interpolate between two recorded poses of one edge only when they are at most this far apart.
DEFAULT_MAX_POSE_GAP_S = 1.0

#: Base frames looked for, in order, to split a chain into ego pose and LiDAR calibration.
BASE_FRAMES = ("base_link", "base_footprint", "ego_vehicle", "ego")


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions [w, x, y, z] at u in [0, 1], the short way."""
    q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
    dot = float(q0 @ q1)
    if dot < 0.0:  # q and -q are one rotation: take the shorter arc
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly equal: the arc is a line to float precision
        q = q0 + u * (q1 - q0)
    else:
        theta = np.arccos(dot)
        q = (np.sin((1 - u) * theta) * q0 + np.sin(u * theta) * q1) / np.sin(theta)
    return q / np.linalg.norm(q)


def record(translation, rotation) -> dict:
    """A pose record (`translation` [3], `rotation` [w, x, y, z]) of plain floats."""
    return {"translation": [float(v) for v in translation],
            "rotation": [float(v) for v in rotation]}  # fmt: skip


def compose(records: list[dict]) -> dict | np.ndarray:
    """parent <- ... <- child as one pose: the record itself for one edge (exact, no
    arithmetic), the identity for none, else the float64 [4, 4] product."""
    if not records:
        return dict(IDENTITY)
    if len(records) == 1:
        return records[0]
    m = np.eye(4)
    for r in records:
        m = m @ pose_matrix(r)
    return m


@dataclass
class _Edge:
    """One dynamic edge child -> parent, its poses in stamp order."""

    parent: str
    stamps: np.ndarray  # int64 [K] ns, strictly increasing
    translations: np.ndarray  # float64 [K, 3]
    rotations: np.ndarray  # float64 [K, 4] w, x, y, z


class TransformTree:
    """The frames of a recording: static edges and time-stamped dynamic ones.

    Each frame has one parent (as in tf2). `lookup(fixed, frame, stamp)` chains the edges from
    `frame` up to `fixed`; a dynamic edge is read at the stamp: its recorded pose where one has
    exactly that stamp (the stored numbers, untouched), else interpolated between the two poses
    around it (translation linearly, rotation by slerp), provided they are at most `max_gap_s`
    apart. A stamp before an edge's first pose or after its last is refused: poses are never
    extrapolated.
    """

    def __init__(self, max_gap_s: float = DEFAULT_MAX_POSE_GAP_S):
        self.max_gap_ns = int(round(max_gap_s * 1e9))
        self.static: dict[str, Transform] = {}
        self._pending: dict[str, list[Transform]] = {}
        self._edges: dict[str, _Edge] = {}

    def add(self, t: Transform, static: bool = False) -> None:
        """Add one edge pose (frame ids without a leading '/')."""
        if not t.parent or not t.child or t.parent == t.child:
            raise PoseError(
                f"a transform needs two different frame ids, found parent {t.parent!r} and "
                f"child {t.child!r}"
            )
        parent = self.parent_of(t.child)
        if parent is not None and parent != t.parent:
            raise PoseError(
                f"frame {t.child!r} has two parents in the recording, {parent!r} and "
                f"{t.parent!r}; a transform tree gives each frame one parent"
            )
        if static:
            self.static[t.child] = t
        else:
            self._pending.setdefault(t.child, []).append(t)
            self._edges.pop(t.child, None)

    def parent_of(self, child: str) -> str | None:
        if child in self.static:
            return self.static[child].parent
        if child in self._pending:
            return self._pending[child][0].parent
        return None

    @property
    def frames(self) -> list[str]:
        names = set(self.static) | set(self._pending)
        names |= {self.parent_of(c) for c in list(names)}
        return sorted(names)

    def __len__(self) -> int:
        return len(self.static) + sum(len(v) for v in self._pending.values())

    def _edge(self, child: str) -> _Edge:
        if child not in self._edges:
            poses = sorted(self._pending[child], key=lambda t: t.stamp_ns)
            stamps = np.array([t.stamp_ns for t in poses], np.int64)
            keep = np.ones(len(poses), bool)
            keep[1:] = np.diff(stamps) > 0  # a stamp given twice: its first pose
            poses = [p for p, k in zip(poses, keep) if k]
            self._edges[child] = _Edge(
                poses[0].parent,
                stamps[keep],
                np.array([p.translation for p in poses], np.float64),
                np.array([p.rotation for p in poses], np.float64),
            )
        return self._edges[child]

    def roots_of(self, frame: str) -> list[str]:
        """`frame` and its ancestors, nearest first."""
        chain, seen = [frame], {frame}
        while (parent := self.parent_of(chain[-1])) is not None:
            if parent in seen:
                raise PoseError(f"the transforms form a loop through {parent!r}")
            chain.append(parent)
            seen.add(parent)
        return chain

    def edge_at(self, child: str, stamp_ns: int) -> dict:
        """The pose record child -> parent at the stamp (see the class docstring)."""
        if child in self.static:
            s = self.static[child]
            return record(s.translation, s.rotation)
        e = self._edge(child)
        i = int(np.searchsorted(e.stamps, stamp_ns))
        if i < len(e.stamps) and e.stamps[i] == stamp_ns:
            return record(e.translations[i], e.rotations[i])
        if i == 0 or i == len(e.stamps):
            raise PoseError(
                f"no pose of {e.parent!r} -> {child!r} around {stamp_ns} ns: the recording has "
                f"them from {e.stamps[0]} to {e.stamps[-1]} ns ({len(e.stamps)} poses); a "
                f"cloud at {_seconds(stamp_ns - (e.stamps[0] if i == 0 else e.stamps[-1]))} s "
                "from that span cannot be placed (poses are never extrapolated)"
            )
        t0, t1 = int(e.stamps[i - 1]), int(e.stamps[i])
        if t1 - t0 > self.max_gap_ns:
            raise PoseError(
                f"a gap of {_seconds(t1 - t0)} s in the poses of {e.parent!r} -> {child!r} "
                f"around {stamp_ns} ns (from {t0} to {t1} ns), more than the "
                f"{_seconds(self.max_gap_ns)} s allowed (--max-pose-gap)"
            )
        u = (stamp_ns - t0) / (t1 - t0)
        translation = (1 - u) * e.translations[i - 1] + u * e.translations[i]
        return record(translation, slerp(e.rotations[i - 1], e.rotations[i], u))

    def lookup(
        self, fixed: str | None, frame: str, stamp_ns: int, base: str | None = None
    ) -> tuple[dict | np.ndarray, dict | np.ndarray]:
        """(ego pose, calibration) of `frame` at the stamp: base -> fixed and frame -> base.

        Args:
            fixed: the frame the sweeps are merged in (None: the root above `frame`).
            frame: the cloud's frame id.
            base: where the chain is split (None: the first of `BASE_FRAMES` on it, else no
                split: the calibration is the identity and the ego pose the whole chain).
        """
        chain = self.roots_of(frame)
        if len(chain) == 1 and frame not in self.frames:
            raise PoseError(
                f"the recording's transforms have no frame {frame!r} (the cloud's frame); they "
                f"know {', '.join(self.frames) or 'no frames'}"
            )
        fixed = chain[-1] if fixed is None else fixed
        if fixed not in chain:
            raise PoseError(
                f"frame {fixed!r} is not above the cloud's frame {frame!r} in the transforms "
                f"(its chain is {' -> '.join(chain)}); pick a fixed frame on it (--fixed-frame)"
            )
        chain = chain[: chain.index(fixed) + 1]
        if base is None:
            base = next((b for b in BASE_FRAMES if b in chain), None)
        elif base not in chain:
            raise PoseError(
                f"base frame {base!r} is not between {fixed!r} and {frame!r} (the chain is "
                f"{' -> '.join(chain)})"
            )
        split = chain.index(base) if base is not None else 0
        # chain[k] -> chain[k + 1] edges; a pose maps child -> parent, composed parent-first
        edges = [self.edge_at(c, stamp_ns) for c in chain[:-1]]
        calib = compose(edges[:split][::-1])
        ego = compose(edges[split:][::-1])
        return ego, calib


def _seconds(ns: int) -> str:
    return f"{ns * 1e-9:.3f}"
