"""A fake nuScenes dataroot for the reader's tests and the devkit cross-check: 1 scene of 2
samples, each a LIDAR_TOP key frame with 2 sweeps before it, a camera key frame to skip, lidarseg
and / or panoptic labels, and every table the nuscenes-devkit loads (numpy only)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np


def quat(axis, angle: float) -> list[float]:
    """[w, x, y, z] of a rotation by `angle` about `axis`."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    return [math.cos(angle / 2), *(math.sin(angle / 2) * k)]


LIDAR_CALIB = {
    "token": "cs_lidar",
    "sensor_token": "sensor_lidar",
    "translation": [0.94, 0.0, 1.84],
    "rotation": quat([0.01, 0.02, 1.0], -math.pi / 2),
    "camera_intrinsic": [],
}
CATEGORY_NAMES = ["vehicle.car", "static.vegetation", "noise", "flat.driveable_surface"]
CATEGORY_16 = [4, 16, 0, 11]


#: Devkit tables this reader does not use, written empty (the devkit loads all of them).
UNUSED_TABLES = ("attribute", "visibility", "instance", "sample_annotation")


def make_dataroot(root: Path, with_lidarseg: bool = True, with_panoptic: bool = False) -> dict:
    """Write the tables and files; return what the test needs to compute the expectations:
    points, poses, stamps, 16-class labels and panoptic instances of the key frames, scene token."""
    rng = np.random.default_rng(7)
    tables = root / "v1.0-mini"
    tables.mkdir(parents=True)
    # LIDAR_TOP chain in time: sw0, sw1, k0 (sample s0), sw2, sw3, k1 (sample s1).
    chain = ["sw0", "sw1", "k0", "sw2", "sw3", "k1"]
    stamps = {t: 1_532_402_927_000_000 + 50_000 * i for i, t in enumerate(chain)}
    sample_of = {"sw0": "s0", "sw1": "s0", "k0": "s0", "sw2": "s1", "sw3": "s1", "k1": "s1"}
    poses, points, sample_data = {}, {}, []
    for i, tok in enumerate(chain):
        poses[tok] = {
            "token": f"ep_{tok}",
            "timestamp": stamps[tok],
            "translation": [600.0 + 0.7 * i, 1600.0 - 0.2 * i, 0.01 * i],
            "rotation": quat([0.02 * i, 0.01, 1.0], 0.4 + 0.03 * i),
        }
        n = 30 + i
        pts = np.c_[
            rng.uniform(-30, 30, (n, 3)), rng.integers(0, 255, n), rng.integers(0, 32, n)
        ].astype(np.float32)
        pts[0, :3] = [0.3, -0.6, -1.5]  # close to the sensor
        pts[1, :3] = [0.3, 1.5, -1.5]  # not close
        points[tok] = pts
        key = tok.startswith("k")
        folder = "samples" if key else "sweeps"
        filename = f"{folder}/LIDAR_TOP/n015__LIDAR_TOP__{stamps[tok]}.pcd.bin"
        (root / filename).parent.mkdir(parents=True, exist_ok=True)
        pts.tofile(root / filename)
        sample_data.append(
            {
                "token": tok,
                "sample_token": sample_of[tok],
                "ego_pose_token": f"ep_{tok}",
                "calibrated_sensor_token": "cs_lidar",
                "timestamp": stamps[tok],
                "fileformat": "pcd",
                "is_key_frame": key,
                "height": 0,
                "width": 0,
                "filename": filename,
                "prev": chain[i - 1] if i else "",
                "next": chain[i + 1] if i + 1 < len(chain) else "",
            }
        )
    # A camera key frame of each sample, which the LiDAR source must skip.
    for s in ("s0", "s1"):
        sample_data.append(
            {
                "token": f"cam_{s}",
                "sample_token": s,
                "ego_pose_token": "ep_k0",
                "calibrated_sensor_token": "cs_cam",
                "timestamp": stamps["k0"],
                "fileformat": "jpg",
                "is_key_frame": True,
                "height": 900,
                "width": 1600,
                "filename": f"samples/CAM_FRONT/{s}.jpg",
                "prev": "",
                "next": "",
            }
        )
    scene_token = "scene_tok_0"
    write = {
        "scene": [
            {
                "token": scene_token,
                "log_token": "log0",
                "nbr_samples": 2,
                "first_sample_token": "s0",
                "last_sample_token": "s1",
                "name": "scene-0061",
                "description": "fake",
            }
        ],
        "sample": [
            {
                "token": "s0",
                "timestamp": stamps["k0"],
                "prev": "",
                "next": "s1",
                "scene_token": scene_token,
            },
            {
                "token": "s1",
                "timestamp": stamps["k1"],
                "prev": "s0",
                "next": "",
                "scene_token": scene_token,
            },
        ],
        "sample_data": sample_data,
        "ego_pose": list(poses.values()),
        "calibrated_sensor": [
            LIDAR_CALIB,
            {
                "token": "cs_cam",
                "sensor_token": "sensor_cam",
                "translation": [1.7, 0.0, 1.5],
                "rotation": [0.5, -0.5, 0.5, -0.5],
                "camera_intrinsic": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
            },
        ],
        "sensor": [
            {"token": "sensor_lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
            {"token": "sensor_cam", "channel": "CAM_FRONT", "modality": "camera"},
        ],
        # lidarseg indices deliberately not in name order
        "category": [
            {"token": f"cat{i}", "name": n, "description": "", "index": idx}
            for i, (n, idx) in enumerate(zip(CATEGORY_NAMES, [3, 0, 2, 1]))
        ],
        "log": [{"token": "log0", "logfile": "n015", "vehicle": "n015", "location": "x"}],
    }
    labels = {}
    if with_lidarseg:
        lidarseg = []
        for tok in ("k0", "k1"):
            general = rng.integers(0, 4, len(points[tok])).astype(np.uint8)
            filename = f"lidarseg/v1.0-mini/{tok}_lidarseg.bin"
            (root / filename).parent.mkdir(parents=True, exist_ok=True)
            general.tofile(root / filename)
            lidarseg.append({"token": tok, "sample_data_token": tok, "filename": filename})
            index_to_16 = {3: 4, 0: 16, 2: 0, 1: 11}  # from the category records above
            labels[tok] = np.array([index_to_16[g] for g in general.tolist()], np.uint8)
        write["lidarseg"] = lidarseg
    instances = {}
    if with_panoptic:
        panoptic = []
        for tok in ("k0", "k1"):
            n = len(points[tok])
            general = rng.integers(0, 4, n)
            thing = np.isin(general, [3])  # vehicle.car (index 3) has instances
            instance = np.where(thing, rng.integers(1, 4, n), 0)
            filename = f"panoptic/v1.0-mini/{tok}_panoptic.npz"
            (root / filename).parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(root / filename, data=(general * 1000 + instance).astype(np.uint16))
            panoptic.append({"token": f"p{tok}", "sample_data_token": tok, "filename": filename})
            index_to_16 = {3: 4, 0: 16, 2: 0, 1: 11}
            panoptic_labels = np.array([index_to_16[g] for g in general.tolist()], np.uint8)
            if not with_lidarseg:
                labels[tok] = panoptic_labels
            instances[tok] = (panoptic_labels, instance.astype(np.uint16))
        write["panoptic"] = panoptic
    write.update({name: [] for name in UNUSED_TABLES})
    # the devkit indexes logs by map and checks that the mask file exists (it is never read)
    (root / "maps").mkdir(exist_ok=True)
    (root / "maps" / "fake.png").write_bytes(b"")
    write["map"] = [
        {"token": "map0", "log_tokens": ["log0"], "category": "", "filename": "maps/fake.png"}
    ]
    for name, records in write.items():
        (tables / f"{name}.json").write_text(json.dumps(records))
    return dict(
        points=points,
        poses=poses,
        stamps=stamps,
        labels=labels,
        panoptic=instances,
        scene_token=scene_token,
    )
