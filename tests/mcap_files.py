"""Shared by the MCAP writer's tests: the classes and colours written, the writer with them, and
readers of the file that share no code with the writer (mcap + mcap_ros2, a numpy view of the
cloud's bytes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from pointocc_runtime.recording.mcap_out import ResultsWriter

NAMES = ["road", "car", "tree"]
COLOURS = [(255, 0, 128), (1, 2, 3), (0, 255, 7)]
META = {"model": "nano.onnx", "input": "scene-0001.mcap"}
POINTS_TOPIC, VOXELS_TOPIC = "/pointocc/points", "/pointocc/occupancy"

# independent of the writer: the layout PointCloud2 declares (x y z intensity rgb float32, label
# uint8, 24-byte step), used to rebuild the points from the decoded bytes
READ_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "rgb", "label"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "u1"],
        "offsets": [0, 4, 8, 12, 16, 20],
        "itemsize": 24,
    }
)
FLOAT32, UINT8 = 7, 2  # sensor_msgs/PointField datatypes
EXPECTED_FIELDS = [
    ("x", 0, FLOAT32, 1),
    ("y", 4, FLOAT32, 1),
    ("z", 8, FLOAT32, 1),
    ("intensity", 12, FLOAT32, 1),
    ("rgb", 16, FLOAT32, 1),
    ("label", 20, UINT8, 1),
]
STAMP = 1_700_000_000_123_456_789  # sec 1700000000, nanosec 123456789
TF_LOG = STAMP - 50_000_000


def packed(colour) -> int:
    r, g, b = colour
    return (r << 16) | (g << 8) | b


def writer(path, **kwargs) -> ResultsWriter:
    args = dict(class_names=NAMES, class_colours=COLOURS, metadata=META)
    args.update(kwargs)
    return ResultsWriter(path, **args)


def decoded(path: Path) -> list[tuple]:
    """(schema, channel, message, decoded) in file order, through mcap_ros2's decoder."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return list(reader.iter_decoded_messages(log_time_order=False))


def summary(path: Path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary()


def rebuild(cloud) -> np.ndarray:
    """A decoded PointCloud2's data as structured rows (width of them)."""
    data = bytes(cloud.data)
    assert len(data) == cloud.row_step * cloud.height
    return np.frombuffer(data, READ_DTYPE, count=cloud.width)


def qos(text: str) -> list[dict]:
    from ruamel.yaml import YAML

    return YAML(typ="safe", pure=True).load(text)
