"""Rigid transforms written independently of the project's modules (axis-angle + Rodrigues), the
reference the dataset and Occ3D tests compare against."""

from __future__ import annotations

import math

import numpy as np


def rodrigues(axis, angle: float) -> np.ndarray:
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def homogeneous(rot: np.ndarray, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, t
    return m


def matrix_from_record(rec: dict) -> np.ndarray:
    """4x4 of a {translation, rotation [w, x, y, z]} record, via its axis-angle."""
    w, *v = np.asarray(rec["rotation"], float) / np.linalg.norm(rec["rotation"])
    s = np.linalg.norm(v)
    angle = 2 * math.atan2(s, w)
    rot = rodrigues(v, angle) if s > 1e-12 else np.eye(3)
    return homogeneous(rot, rec["translation"])


def apply(m: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return (np.c_[xyz, np.ones(len(xyz))] @ m.T)[:, :3]
