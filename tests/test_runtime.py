"""The torch-free runtime: pipeline outputs, parity with PyTorch, streaming, files and errors."""

import json
import shutil

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pointocc_export.parity import MAX_REL, MIN_LABEL_AGREEMENT, compare, parity
from pointocc_runtime.io import read_points, save_labels
from pointocc_runtime.model_dir import FORMAT_VERSION, ModelDirError, read_model_dir
from pointocc_runtime.pipeline import Pipeline
from pointocc_runtime.preprocess import PointsError, occupancy_queries
from pointocc_runtime.synthetic import toy_sweep
from pointocc_runtime.upsample import grid_labels, occupancy_argmax, upsample_slabs


def test_segment_returns_one_label_1_to_16_per_point(exported):
    path, _ = exported("nano-seg")
    pipe = Pipeline.from_dir(path)
    points = toy_sweep(3000, seed=1)
    labels, logits = pipe.segment(points, return_logits=True)
    assert labels.dtype == np.uint8 and labels.shape == (3000,)
    assert labels.min() >= 1 and labels.max() <= 16  # noise (0) is never predicted
    assert np.array_equal(labels, logits[:, 1:].argmax(1) + 1)
    assert set(pipe.timings) == {"preprocess", "projector", "backbone", "head"}


@pytest.mark.parametrize("name", ["nano-occ", "nano-occ@r2"])
def test_occupancy_returns_the_full_grid_and_optionally_the_coarse_logits(exported, name):
    """nano-occ's head answers the full grid (its labels are the argmax); at ratio 2 the head's
    grid is half the size and is upsampled."""
    path, model = exported(name)
    ratio = model.config.occ_coarse_ratio
    assert ratio == (2 if name.endswith("@r2") else 1)
    pipe = Pipeline.from_dir(path)
    labels, coarse = pipe.occupancy(toy_sweep(3000, seed=1), return_coarse=True)
    assert labels.dtype == np.uint8 and labels.shape == model.config.occ_size
    assert coarse.shape == (17, *(n // ratio for n in model.config.occ_size))
    assert set(pipe.timings) == {"preprocess", "projector", "backbone", "head", "upsample"}
    if ratio == 1:
        np.testing.assert_array_equal(labels, coarse.argmax(0))
    else:
        np.testing.assert_array_equal(labels, occupancy_argmax(coarse))


def test_grid_labels_are_the_argmax_at_ratio_1_and_refuse_other_ratios():
    coarse = np.random.default_rng(4).standard_normal((17, 6, 5, 4)).astype(np.float32)
    coarse[:, 0, 0, 0] = 1.0  # a tie everywhere: the first class, like torch's argmax
    got = grid_labels(coarse, 1)
    assert got.dtype == np.uint8 and got.shape == (6, 5, 4) and got[0, 0, 0] == 0
    np.testing.assert_array_equal(got, torch.from_numpy(coarse).argmax(0).numpy())
    np.testing.assert_array_equal(grid_labels(coarse, 2), occupancy_argmax(coarse))
    with pytest.raises(ValueError, match="coarsened by 1 or 2, not 4"):
        grid_labels(coarse, 4)


@pytest.mark.parametrize("slab", [1, 5, 8, 100])
def test_numpy_streamed_upsampling_matches_torch_trilinear(slab):
    """Same interpolation as F.interpolate(trilinear, align_corners=False) up to float32 rounding
    of a different summation order (measured 2e-7 on unit-scale logits; bound 1e-5)."""
    rng = np.random.default_rng(0)
    coarse = rng.standard_normal((17, 9, 7, 5)).astype(np.float32)
    ref = F.interpolate(
        torch.from_numpy(coarse)[None], scale_factor=2, mode="trilinear", align_corners=False
    )[0].numpy()
    parts = dict(upsample_slabs(coarse, slab))
    fine = np.concatenate([parts[k] for k in sorted(parts)], axis=1)
    assert fine.shape == ref.shape
    assert np.abs(fine - ref).max() < 1e-5
    labels = occupancy_argmax(coarse, slab)  # mixed blocks `slab` at a time
    assert np.array_equal(occupancy_argmax(coarse), labels)
    top2 = np.sort(ref, axis=0)[-2:]
    clear = (top2[1] - top2[0]) > 1e-4
    assert np.array_equal(labels[clear], ref.argmax(0)[clear])


def test_upsampling_argmax_copies_uniform_blocks_and_interpolates_mixed_ones():
    """A volume of class slabs (most 2x2x2 blocks uniform) with noisy boundaries: the labels of
    both kinds of block equal torch's trilinear argmax wherever its top two are 1e-4 apart."""
    rng = np.random.default_rng(3)
    shape = (17, 12, 10, 6)
    coarse = rng.standard_normal(shape).astype(np.float32)
    region = (np.arange(12)[:, None, None] // 4 + np.arange(10)[None, :, None] // 5) % 17
    x, y, z = np.indices(shape[1:])
    coarse[region[x, y, 0] + 1, x, y, z] += 6.0  # a clear winner per region
    ref = F.interpolate(
        torch.from_numpy(coarse)[None], scale_factor=2, mode="trilinear", align_corners=False
    )[0].numpy()
    labels = occupancy_argmax(coarse, chunk=7)
    top2 = np.sort(ref, axis=0)[-2:]
    clear = (top2[1] - top2[0]) > 1e-4
    assert clear.mean() > 0.99
    assert np.array_equal(labels[clear], ref.argmax(0)[clear])
    assert labels.shape == (24, 20, 12) and labels.dtype == np.uint8
    assert set(np.unique(labels)) == set(np.unique(region + 1))


@pytest.mark.parametrize("name", ["nano-seg", "nano-occ", "nano-occ@r2"])
def test_parity_on_a_generated_sweep(exported, name):
    path, model = exported(name)
    doc = parity(model, path, toy_sweep(6000, seed=7), repeats=3)
    for g in ("projector", "backbone", "head", "head.native"):  # and the head's other form
        assert doc["graphs"][g]["max_rel"] <= MAX_REL, (g, doc["graphs"][g])
        assert doc["graphs"][g]["cosine"] > 0.999999
    assert doc["label_agreement"] >= MIN_LABEL_AGREEMENT
    assert doc["deterministic"] is True
    assert doc["threads_equal"] is True
    assert doc["passed"] is True


def test_parity_names_the_graph_that_differs_between_thread_counts(exported, monkeypatch):
    """A backbone whose outputs move by 1e-5 at one thread (as OpenVINO's projector once did by
    6e-7 on one CPU) fails threads_equal, and the report names it, and it alone: every other
    graph on the CPU provider is bitwise the same at 1 and 2 threads."""
    from pointocc_export.parity import format_parity
    from pointocc_runtime.session import GraphSession

    init, run = GraphSession.__init__, GraphSession.run

    def init_recording(self, path, contract, threads=None, *args, **kwargs):
        init(self, path, contract, threads, *args, **kwargs)
        self.threads = threads

    def run_wobbling(self, feed):
        out = run(self, feed)
        one = self.threads == 1 and self.contract.name == "backbone"
        return [x * np.float32(1 + 1e-5) for x in out] if one else out

    monkeypatch.setattr(GraphSession, "__init__", init_recording)
    monkeypatch.setattr(GraphSession, "run", run_wobbling)
    path, model = exported("nano-occ")
    doc = parity(model, path, toy_sweep(6000, seed=7), repeats=1)
    assert doc["threads_equal"] is False and doc["passed"] is False
    assert doc["threads"]["backbone"] == pytest.approx(1e-5, rel=1e-2)
    others = {g: r for g, r in doc["threads"].items() if g != "backbone"}
    assert {"projector", "grid_head", "grid_head.native", "head", "point_stats0"} <= set(others)
    assert all(r == 0 for r in others.values()), others
    assert "not the same at 1 and 2 threads (max_rel): backbone 1.0e-05;" in format_parity(doc)


@pytest.mark.parametrize("name, scan", [("nano-seg", "real_keyframe"), ("nano-occ", "real_sweeps")])
def test_parity_on_real_scans(exported, request, name, scan):
    """A real nuScenes key frame (34,688 points) and 10-sweep cloud (271,156 points)."""
    path, model = exported(name)
    doc = parity(model, path, request.getfixturevalue(scan), repeats=2)
    assert all(g["max_rel"] <= MAX_REL for g in doc["graphs"].values()), doc["graphs"]
    assert doc["label_agreement"] >= MIN_LABEL_AGREEMENT
    assert doc["deterministic"] and doc["threads_equal"]


def test_query_chunk_size_changes_no_label(exported):
    path, model = exported("nano-occ")
    pipe = Pipeline.from_dir(path)
    prepared = pipe.prepare(toy_sweep(3000, seed=2))
    tpv = pipe.tpv(prepared)
    queries = occupancy_queries(model.config)
    base = pipe.query(tpv, queries, chunk=len(queries))
    for chunk in (999, 4096, 20000):
        other = pipe.query(tpv, queries, chunk=chunk)
        assert np.array_equal(other.argmax(1), base.argmax(1))
        assert compare(other, base)["max_rel"] < 1e-6


def test_a_changed_graph_file_is_refused_by_name(exported, tmp_path):
    src, _ = exported("nano-seg")
    bad = tmp_path / "model"
    shutil.copytree(src, bad)
    with open(bad / "head.onnx", "r+b") as fh:
        fh.seek(100)
        byte = fh.read(1)
        fh.seek(100)
        fh.write(bytes([byte[0] ^ 0xFF]))
    with pytest.raises(ModelDirError, match="head.onnx does not match its sha256"):
        Pipeline.from_dir(bad)


def test_an_incompatible_model_directory_is_refused(exported, tmp_path):
    src, _ = exported("nano-seg")
    bad = tmp_path / "model"
    shutil.copytree(src, bad)
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["format_version"] = 99
    (bad / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelDirError, match="format version 99.*re-export"):
        read_model_dir(bad)
    # the previous version pooled without the original's floor on some planes: named as such
    manifest["format_version"] = 2
    (bad / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelDirError, match="version 2: .*without the original's floor.*Re-export"):
        read_model_dir(bad)
    # versions 3 and 4 differ in the grid head only: read for a segmentation model, refused for
    # occupancy with what changed
    for version, changed in ((3, "per-column side taps"), (4, "the frame's whole tables")):
        manifest["format_version"] = version
        manifest["config"]["task"] = "seg"
        (bad / "manifest.json").write_text(json.dumps(manifest))
        assert read_model_dir(bad).config.task == "seg"
        manifest["config"]["task"] = "occ"
        (bad / "manifest.json").write_text(json.dumps(manifest))
        with pytest.raises(
            ModelDirError, match=f"version {version}: its grid head takes {changed}.*Re-export"
        ) as err:
            read_model_dir(bad)
        assert "retraining" not in str(err.value)  # the weights are unchanged, only the graph
    manifest["config"]["task"] = "seg"
    # a config inside the manifest written with the old per-plane floor
    manifest["format_version"] = FORMAT_VERSION
    config = manifest["config"]
    del config["pooling"]
    config["pool_zero_floor"] = [False, False, False]
    (bad / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelDirError, match="manifest.json: config 'nano-seg' .* Re-export"):
        read_model_dir(bad)
    (bad / "manifest.json").unlink()
    with pytest.raises(ModelDirError, match="no manifest.json"):
        read_model_dir(bad)


@pytest.mark.parametrize(
    "points, match",
    [
        (np.zeros((10, 3), np.float32), r"\[N, 4\].*got shape \[10, 3\]"),
        (np.zeros((10,), np.float32), r"got shape \[10\]"),
        (np.zeros((10, 4), np.int32), "must be floating point.*int32"),
        (np.zeros((0, 4), np.float32), "empty"),
        (
            np.array([[0, 0, 0, 0], [np.nan, 1, 1, 1]], np.float32),
            "1 of 2 points are invalid: 1 hold NaN",
        ),
        (np.array([[0, 0, 0, 0], [np.inf, 1, 1, 1]], np.float32), "NaN or Inf"),
    ],
)
def test_bad_points_get_a_clear_error(exported, points, match):
    pipe = Pipeline.from_dir(exported("nano-seg")[0])
    with pytest.raises(PointsError, match=match):
        pipe.segment(points)


def test_float64_points_are_converted_silently(exported):
    pipe = Pipeline.from_dir(exported("nano-seg")[0])
    points = toy_sweep(2000, seed=3)
    assert np.array_equal(pipe.segment(points.astype(np.float64)), pipe.segment(points))


def test_readers_by_extension_and_by_format(tmp_path):
    pts5 = toy_sweep(100)
    pts5.tofile(tmp_path / "a.pcd.bin")
    pts5[:, :4].tofile(tmp_path / "b.bin")
    np.save(tmp_path / "c.npy", pts5)
    assert np.array_equal(read_points(tmp_path / "a.pcd.bin"), pts5)
    assert np.array_equal(read_points(tmp_path / "b.bin"), pts5[:, :4])
    assert np.array_equal(read_points(tmp_path / "c.npy"), pts5)
    # a nuScenes scan read as 4-float records shifts its columns: refused, with the likely format
    with pytest.raises(PointsError, match="not a kitti point file.*pass --format nuscenes"):
        read_points(tmp_path / "a.pcd.bin", "kitti")
    toy_sweep(101)[:, :4].tofile(tmp_path / "odd.bin")  # 1616 bytes: 80.8 five-float records
    with pytest.raises(PointsError, match="1616 bytes is not a whole number of 5-float32"):
        read_points(tmp_path / "odd.bin", "nuscenes")
    (tmp_path / "d.txt").write_text("1 2 3")
    with pytest.raises(PointsError, match="cannot tell the point format"):
        read_points(tmp_path / "d.txt")


def test_real_semantickitti_scan_reads_as_four_columns():
    from conftest import shared_file

    path = shared_file("semantickitti", "*.bin")
    points = read_points(path)
    assert points.shape == (123389, 4)


def test_label_files_are_written_atomically_in_each_format(tmp_path):
    labels = np.arange(1, 17, dtype=np.uint8).repeat(3)
    save_labels(tmp_path / "s.bin", labels)
    assert np.array_equal(np.fromfile(tmp_path / "s.bin", np.uint8), labels)
    save_labels(tmp_path / "s.npz", labels, logits=np.ones((48, 17), np.float32))
    with np.load(tmp_path / "s.npz") as z:
        assert np.array_equal(z["labels"], labels) and z["logits"].shape == (48, 17)
    with pytest.raises(ValueError, match="use a .bin, .npy or .npz"):
        save_labels(tmp_path / "s.txt", labels)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.bin", "s.npz"]


def test_on_stage_reports_every_stage_as_it_starts(exported):
    """The progress hook sees the stages in the order they run, each before its time is taken."""
    pipeline = Pipeline.from_dir(exported("nano-occ")[0])
    seen: list[tuple[str, tuple[str, ...]]] = []
    pipeline.on_stage = lambda stage: seen.append((stage, tuple(pipeline.timings)))
    pipeline.occupancy(toy_sweep(3000, seed=2))
    order = list(dict.fromkeys(stage for stage, _ in seen))
    assert order == ["preprocess", "projector", "backbone", "head", "upsample"]
    assert ("upsample", ("preprocess", "projector", "backbone", "head")) in seen
