"""Training: schedule, exact resume, DDP equals a single process, learning, evaluation."""

import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pointocc.cli import main
from pointocc.data.augment import augment_occupancy, augment_points, in_sector, swap_sector
from pointocc.data.sources import FolderSource, SourceError, open_source
from pointocc.model import load_checkpoint
from pointocc.train import Trainer, TrainSettings, learning_rate
from pointocc_runtime.config import get_config

TESTS = Path(__file__).resolve().parent

#: Biases followed (through linear maps only) by a batch-statistics BatchNorm: the point MLP's
#: and the backbone output norms' (which feed the FPN's bias-free convs). The normalisation
#: removes any constant shift, so their gradient is 0 in exact arithmetic and rounding noise in
#: float32, which Adam's normalised step turns into lr-sized moves of arbitrary sign. They never
#: affect an output.
CANCELLED_BY_BATCHNORM = {f"lidar_tokenizer.point_mlp.{i}.bias" for i in (0, 1, 4, 7)} | {
    f"lidar_backbone.norm{i}.bias" for i in (1, 2, 3)
}


def test_learning_rate_warms_up_linearly_then_decays_by_cosine():
    s = TrainSettings(iters=1000, warmup_iters=100)
    assert learning_rate(0, 1000, s) == pytest.approx(1e-5)
    assert learning_rate(50, 1000, s) == pytest.approx(1e-5 + (2e-4 - 1e-5) / 2)
    assert learning_rate(100, 1000, s) == pytest.approx(2e-4)
    mid = 100 + 450
    assert learning_rate(mid, 1000, s) == pytest.approx(1e-6 + 0.5 * (2e-4 - 1e-6))
    assert learning_rate(1000, 1000, s) == pytest.approx(1e-6)
    lrs = [learning_rate(i, 1000, s) for i in range(100, 1001)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))  # monotone after warm-up
    assert math.isclose(max(lrs), 2e-4)


def test_augmentation_is_a_rigid_xy_transform_with_scale_and_shift():
    rng = np.random.default_rng(0)
    points = rng.normal(0, 10, (500, 5)).astype(np.float32)
    out = augment_points(points, np.random.default_rng(1))
    assert np.array_equal(out[:, 3:], points[:, 3:])
    # pairwise xy distances scale by one factor in [0.95, 1.05]; z differences are unchanged
    d_in = np.linalg.norm(points[1:, :2] - points[:-1, :2], axis=1)
    d_out = np.linalg.norm(out[1:, :2] - out[:-1, :2], axis=1)
    ratio = d_out / d_in
    assert 0.95 <= ratio.mean() <= 1.05 and np.ptp(ratio) < 1e-4
    np.testing.assert_allclose(np.diff(out[:, 2]), np.diff(points[:, 2]), atol=1e-4)


def _voxel_of(points, config):
    """The occupancy voxel index of each point (float64: no rounding at the voxel walls)."""
    lo, hi = np.array(config.occ_range[:3]), np.array(config.occ_range[3:])
    size = (hi - lo) / np.array(config.occ_size)
    return np.floor((points[:, :3].astype(np.float64) - lo) / size).astype(np.int64)


def test_occupancy_augmentation_keeps_every_point_on_its_labelled_voxel():
    """Under each grid symmetry a point lands on the voxel holding its old voxel's label, so the
    points and the ground truth stay aligned; all 8 symmetries occur; other columns unchanged."""
    config = get_config("nano-occ")
    frame = open_source("synthetic:1", config)[0]
    lo, hi = np.array(config.occ_range[:3]), np.array(config.occ_range[3:])
    inside = np.all((frame.points[:, :3] > lo) & (frame.points[:, :3] < hi), axis=1)
    points = frame.points[inside]
    before = frame.occupancy[tuple(_voxel_of(points, config).T)]
    assert (before != 0).mean() > 0.9  # the test means something: points sit on occupied voxels
    seen = set()
    for seed in range(40):
        out, occ = augment_occupancy(points, frame.occupancy, np.random.default_rng(seed))
        assert occ.shape == frame.occupancy.shape and occ.flags.c_contiguous
        assert np.array_equal(np.sort(occ, axis=None), np.sort(frame.occupancy, axis=None))
        np.testing.assert_array_equal(occ[tuple(_voxel_of(out, config).T)], before)
        np.testing.assert_array_equal(out[:, 2:], points[:, 2:])
        seen.add((tuple(np.sign(out[0, :2] * points[0, :2])), abs(out[0, 0]) == abs(points[0, 0])))
    assert len(seen) == 8


def test_occupancy_augmentation_is_refused_where_it_does_not_apply(tmp_path):
    settings = TrainSettings(iters=1, occ_augment=True)
    seg = get_config("nano-seg")
    with pytest.raises(ValueError, match="needs an occupancy config"):
        Trainer(seg, open_source("synthetic:1", seg), tmp_path, settings, log=lambda s: None)
    occ = get_config("nano-occ")
    shifted = dataclasses.replace(occ, occ_range=(-40.0, -51.2, -5.0, 51.2, 51.2, 3.0))
    with pytest.raises(ValueError, match="square grid centred on the sensor"):
        Trainer(shifted, [], tmp_path, settings, log=lambda s: None)


def test_a_swapped_sector_holds_the_other_scenes_points_and_columns():
    """Inside the sector every point and label column is scene B's, outside scene A's; points
    still sit on occupied voxels of the mixed grid; an empty sector leaves A unchanged."""
    config = get_config("nano-occ")
    a, b = open_source("synthetic:2", config)
    start, width = 2.5, 2.0  # wraps past +pi
    points, occ = swap_sector(a.points, a.occupancy, b.points, b.occupancy, start, width,
                              config.occ_range)  # fmt: skip
    from_a = a.points[~in_sector(a.points[:, :2], start, width)]
    from_b = b.points[in_sector(b.points[:, :2], start, width)]
    assert len(from_a) and len(from_b)
    np.testing.assert_array_equal(points, np.concatenate([from_a, from_b]))
    lo, hi = np.array(config.occ_range[:3]), np.array(config.occ_range[3:])
    step = (hi - lo) / np.array(config.occ_size)
    ix, iy = np.meshgrid(*(np.arange(n) for n in config.occ_size[:2]), indexing="ij")
    centres = np.stack([lo[0] + (ix + 0.5) * step[0], lo[1] + (iy + 0.5) * step[1]], -1)
    swapped = in_sector(centres.reshape(-1, 2), start, width).reshape(ix.shape)
    assert 0.2 < swapped.mean() < 0.45  # about width / 2 pi of the columns
    np.testing.assert_array_equal(occ[swapped], b.occupancy[swapped])
    np.testing.assert_array_equal(occ[~swapped], a.occupancy[~swapped])
    inside = np.all((points[:, :3] > lo) & (points[:, :3] < hi), axis=1)
    on = occ[tuple(_voxel_of(points[inside], config).T)]
    assert (on != 0).mean() > 0.9  # the points and the mixed ground truth still agree
    same, same_occ = swap_sector(a.points, a.occupancy, b.points, b.occupancy, 1.0, 0.0,
                                 config.occ_range)  # fmt: skip
    np.testing.assert_array_equal(same, a.points)
    np.testing.assert_array_equal(same_occ, a.occupancy)


def test_sector_mixing_is_drawn_per_frame_and_repeats_exactly(tmp_path):
    """occ_mix 1 gives every frame another scene's sector, from the frame's own rng: two runs
    reach the same weights, and they differ from an unmixed run; bad settings are refused."""
    config = get_config("nano-occ")
    source = open_source("synthetic:2", config)
    quiet = dict(log=lambda s: None)
    mixed = TrainSettings(iters=1, warmup_iters=0, occ_mix=1.0, log_every=100)
    trainer = Trainer(config, source, tmp_path / "probe", mixed, **quiet)
    frame = trainer.frame(0, np.random.default_rng(0))
    assert frame.name == "synthetic-0+synthetic-1" and frame.point_labels is None
    assert not np.array_equal(frame.occupancy, source[0].occupancy)
    runs = {}
    for name, settings in (
        ("a", mixed),
        ("b", mixed),
        ("plain", dataclasses.replace(mixed, occ_mix=0.0)),
    ):
        Trainer(config, source, tmp_path / name, settings, **quiet).fit()
        runs[name] = _state(tmp_path / name / "last.pt")
    for key in runs["a"]:
        torch.testing.assert_close(runs["a"][key], runs["b"][key], rtol=0, atol=0)
    assert any(not torch.equal(runs["a"][k], runs["plain"][k]) for k in runs["a"])
    seg = get_config("nano-seg")
    with pytest.raises(ValueError, match="needs an occupancy config"):
        Trainer(seg, open_source("synthetic:2", seg), tmp_path, mixed, **quiet)
    with pytest.raises(ValueError, match=r"probability in \[0, 1\], got 1.5"):
        Trainer(config, source, tmp_path, dataclasses.replace(mixed, occ_mix=1.5), **quiet)
    with pytest.raises(ValueError, match="at least 2"):
        Trainer(config, open_source("synthetic:1", config), tmp_path, mixed, **quiet)


def _state(path, key="state_dict"):
    return torch.load(path, map_location="cpu", weights_only=True)[key]


@pytest.mark.parametrize(
    "preset, iters, batch, stop, ema",
    [("nano-seg", 4, 2, 2, 0.0), ("nano-occ", 3, 1, 1, 0.0), ("nano-occ", 3, 1, 1, 0.9)],
)
def test_interrupted_and_resumed_run_reaches_the_same_weights(
    tmp_path, preset, iters, batch, stop, ema
):
    """Both tasks' training paths (occupancy samples its grid by `GridSampling`), and with a
    weight average, both the average and the optimised weights."""
    config = get_config(preset)
    source = open_source("synthetic:3", config)
    settings = TrainSettings(
        iters=iters, batch=batch, warmup_iters=1, seed=0, log_every=100, ema=ema
    )
    Trainer(config, source, tmp_path / "straight", settings, log=lambda s: None).fit()
    resumed = Trainer(config, source, tmp_path / "resumed", settings, log=lambda s: None)
    resumed.fit(stop_after=stop)
    assert torch.load(tmp_path / "resumed" / "last.pt", weights_only=True)["global_iter"] == stop
    # the run goes on past its checkpoint and is killed: its log holds steps the resume repeats
    shutil.copy(tmp_path / "resumed" / "last.pt", tmp_path / "at_stop.pt")
    resumed.fit()
    with open(tmp_path / "resumed" / "train_log.jsonl", "a") as fh:
        fh.write('{"iter": ')  # and the kill cut its last line short
    again = Trainer(config, source, tmp_path / "resumed", settings, log=lambda s: None)
    again.resume(tmp_path / "at_stop.pt")
    again.fit()
    logs = [(tmp_path / run / "train_log.jsonl").read_text() for run in ("straight", "resumed")]
    assert [json.loads(line)["iter"] for line in logs[1].splitlines()] == list(range(1, iters + 1))
    assert logs[1] == logs[0]  # each step once, with the same loss, lr and gradient norm
    a, b = _state(tmp_path / "straight" / "last.pt"), _state(tmp_path / "resumed" / "last.pt")
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    if ema:
        a = _state(tmp_path / "straight" / "last.pt", "train_state_dict")
        b = _state(tmp_path / "resumed" / "last.pt", "train_state_dict")
        assert all(torch.equal(a[key], b[key]) for key in a)
    # and the weights did move
    fresh = Trainer(config, source, tmp_path / "x", settings, log=lambda s: None).model
    assert not torch.equal(fresh.state_dict()["tpv_aggregator.classifier.weight"],
                           a["tpv_aggregator.classifier.weight"])  # fmt: skip


def test_the_weight_average_follows_its_ramped_decay_and_copies_integer_buffers():
    from pointocc.train import WeightAverage

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2))
    average = WeightAverage(net, 0.5)
    start = {k: v.clone() for k, v in net.state_dict().items()}
    expect = {k: v.clone() for k, v in start.items() if v.dtype.is_floating_point}
    for step in range(3):  # decays min(0.5, 1/10, 2/11, 3/12) = 0.1, 0.18.., 0.25
        net(torch.randn(4, 3))  # BatchNorm's running statistics and its batch count move
        with torch.no_grad():
            for p in net.parameters():
                p.add_(1.0)
        d = min(0.5, (1 + step) / (10 + step))
        for k, v in net.state_dict().items():
            if k in expect:
                expect[k] = d * expect[k] + (1 - d) * v
        average.update(net, step)
    ours = average.model.state_dict()
    for k, v in expect.items():
        torch.testing.assert_close(ours[k], v, rtol=0, atol=1e-6)
    assert int(ours["1.num_batches_tracked"]) == 3  # copied, not averaged
    assert not average.model.training
    assert not any(p.requires_grad for p in average.model.parameters())
    with pytest.raises(ValueError, match=r"--ema is a decay in \(0, 1\), e.g. 0.998; got 1.0"):
        WeightAverage(net, 1.0)


def test_a_run_with_a_weight_average_ships_it_and_resumes_only_with_one(tmp_path):
    """The checkpoint's state_dict (what eval and export load) is the average, the optimised
    weights ride beside it; a run's resume must keep (or not keep) an average as it did."""
    config = get_config("nano-occ")
    source = open_source("synthetic:2", config)
    quiet = {"log": lambda s: None}
    settings = TrainSettings(iters=2, warmup_iters=1, log_every=100, ema=0.9)
    trainer = Trainer(config, source, tmp_path / "ema", settings, **quiet)
    trainer.fit()
    path = tmp_path / "ema" / "last.pt"
    shipped, optimised = _state(path), _state(path, "train_state_dict")
    for key, value in trainer.ema.model.state_dict().items():
        assert torch.equal(shipped[key], value), key
    for key, value in trainer.model.state_dict().items():
        assert torch.equal(optimised[key], value), key
    name = "tpv_aggregator.classifier.weight"
    assert not torch.equal(shipped[name], optimised[name])
    assert torch.equal(load_checkpoint(str(path)).state_dict()[name], shipped[name])
    plain = Trainer(config, source, tmp_path / "plain", dataclasses.replace(settings, ema=0.0),
                    **quiet)  # fmt: skip
    with pytest.raises(ValueError, match="keeps a weight average; resume with the --ema"):
        plain.resume(path)
    plain.fit()
    with pytest.raises(ValueError, match="keeps no weight average; resume with the --ema"):
        Trainer(config, source, tmp_path / "x", settings, **quiet).resume(
            tmp_path / "plain" / "last.pt"
        )


@pytest.mark.parametrize("preset, port", [("nano-seg", 29533), ("nano-occ", 29534)])
def test_ddp_with_two_cpu_processes_equals_one_process_with_batch_two(tmp_path, preset, port):
    """torchrun, gloo: 2 ranks x 1 frame average their gradients exactly like 1 process x 2
    frames; float32 all-reduce rounding leaves differences far below 1e-5.

    Both sides run torch on one thread. The pooling's floor at 0 makes the gradient jump where a
    pooled feature crosses 0, so forwards that differ in the last bit (another thread count sums
    in another order) could route a whole point's gradient elsewhere; on one thread each frame's
    forward is the same computation in both runs."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    worker = str(TESTS / "ddp_worker.py")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
           "--master-port", str(port), worker, str(tmp_path / "ddp"), preset]  # fmt: skip
    subprocess.run(cmd, check=True, env=env, capture_output=True, timeout=600)
    sys.path.insert(0, str(TESTS))
    import ddp_worker

    settings = TrainSettings(iters=3, batch=2, warmup_iters=1, seed=0, log_every=100)
    config = ddp_worker.config(preset)
    single = Trainer(
        config, open_source("synthetic:4", config), tmp_path / "one", settings, log=lambda s: None
    )
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        single.fit()
    finally:
        torch.set_num_threads(threads)
    a, b = _state(tmp_path / "ddp" / "last.pt"), _state(tmp_path / "one" / "last.pt")
    for key in a:
        if key in CANCELLED_BY_BATCHNORM:
            continue
        torch.testing.assert_close(a[key], b[key], atol=1e-5, rtol=1e-4, msg=key)
    # the skipped biases cannot change any output: the model computes the same logits
    ddp_model = load_checkpoint(str(tmp_path / "ddp" / "last.pt"))
    points = open_source("synthetic:1", config, "val")[0].points
    with torch.no_grad():
        torch.testing.assert_close(ddp_model(points), single.model.eval()(points), atol=1e-4,
                                   rtol=1e-4)  # fmt: skip


def test_training_overfits_one_scene(tmp_path):
    """30 steps on a single synthetic scene: the loss falls by more than a third."""
    config = get_config("nano-seg")
    source = open_source("synthetic:1", config)
    settings = TrainSettings(iters=30, warmup_iters=3, lr=2e-3, augment=False, log_every=100)
    Trainer(config, source, tmp_path, settings, log=lambda s: None).fit()
    losses = [json.loads(line)["loss"] for line in open(tmp_path / "train_log.jsonl")]
    assert len(losses) == 30
    assert np.mean(losses[-5:]) < 0.67 * np.mean(losses[:5]), losses


def test_train_and_eval_commands_write_checkpoint_logs_and_metrics(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["train", "--config", "nano-occ", "--data", "synthetic:2", "--val", "synthetic:1",
               "--out", str(out), "--iters", "2", "--warmup", "1",
               "--occ-mix", "0.5", "--ema", "0.9"])  # fmt: skip
    assert rc == 0
    assert {"last.pt", "train_log.jsonl", "eval_log.jsonl"} <= {p.name for p in out.iterdir()}
    settings = json.loads(torch.load(out / "last.pt", weights_only=True)["settings"])
    assert settings["occ_mix"] == 0.5 and settings["occ_augment"] is False
    assert settings["ema"] == 0.9
    (epoch,) = [json.loads(line) for line in (out / "eval_log.jsonl").read_text().splitlines()]
    assert set(epoch["optimised"]) == {"miou", "geometry_iou"}  # beside the average's own
    model = load_checkpoint(str(out / "last.pt"))
    assert model.config == get_config("nano-occ")
    capsys.readouterr()
    assert main(["eval", "--checkpoint", str(out / "last.pt"), "--data", "synthetic:1",
                 "--json"]) == 0  # fmt: skip
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) == {"task", "miou", "iou", "geometry_iou", "training_grid", "split",
                        "tta_views"}  # fmt: skip
    assert doc["task"] == "occ" and len(doc["iou"]) == 16 and doc["split"] == "val"
    assert doc["tta_views"] == 1
    assert 0 <= doc["geometry_iou"] <= 1
    assert set(doc["training_grid"]) == {"miou", "geometry_iou", "iou"}
    assert all(v is None or 0 <= v <= 1 for v in doc["iou"].values())

    # --split train scores the training seeds (scene 0), not the held-out ones
    from pointocc.data.sources import SyntheticSource
    from pointocc.evaluate import evaluate

    assert main(["eval", "--checkpoint", str(out / "last.pt"), "--data", "synthetic:1",
                 "--split", "train", "--json"]) == 0  # fmt: skip
    train_doc = json.loads(capsys.readouterr().out)
    assert train_doc["split"] == "train"
    on_seed_0 = evaluate(model, SyntheticSource(model.config, 1, first_seed=0))
    assert train_doc["geometry_iou"] == on_seed_0["geometry_iou"] != doc["geometry_iou"]

    # the trained checkpoint exports, and the ONNX pipeline gives PyTorch's labels
    from pointocc.evaluate import predict
    from pointocc_runtime.pipeline import Pipeline

    capsys.readouterr()
    rc = main(["export", "--config", "nano-occ", "--checkpoint", str(out / "last.pt"),
               "--out", str(tmp_path / "onnx")])  # fmt: skip
    assert rc == 0
    points = open_source("synthetic:1", model.config, "val")[0].points
    onnx_labels = Pipeline.from_dir(tmp_path / "onnx").occupancy(points)
    assert (onnx_labels == predict(model.eval(), points)).mean() >= 0.9999


def test_training_on_semantickitti_uses_its_own_class_set(tmp_path, capsys):
    from conftest import DATA

    if not (DATA / "semantickitti").is_dir():
        pytest.skip("../shared/data/semantickitti is absent")
    source = f"semantickitti:{DATA / 'semantickitti'}"
    out = tmp_path / "kitti"
    rc = main(["train", "--config", "nano-seg-kitti", "--data", source, "--val", source,
               "--out", str(out), "--iters", "2", "--warmup", "1"])  # fmt: skip
    assert rc == 0
    capsys.readouterr()
    assert main(["eval", "--checkpoint", str(out / "last.pt"), "--data", source, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert list(doc["iou"]) == list(get_config("nano-seg-kitti").class_names[1:])
    assert doc["iou"]["road"] is not None  # present in the scan


def test_bf16_autocast_trains_on_cpu_with_finite_fp32_losses(tmp_path):
    """--amp on: the model runs under bf16 autocast, the losses stay fp32 and finite, and the
    weights move and stay float32."""
    config = get_config("nano-occ")
    source = open_source("synthetic:1", config)
    settings = TrainSettings(iters=2, warmup_iters=1, amp=True, log_every=100)
    trainer = Trainer(config, source, tmp_path, settings, log=lambda s: None)
    before = trainer.model.tpv_aggregator.classifier.weight.detach().clone()
    trainer.fit()
    losses = [json.loads(line)["loss"] for line in open(tmp_path / "train_log.jsonl")]
    assert len(losses) == 2 and all(np.isfinite(losses))
    after = trainer.model.tpv_aggregator.classifier.weight
    assert after.dtype == torch.float32 and not torch.equal(after, before)


def test_folder_source_reads_the_nuscenes_seq_layout():
    from conftest import DATA

    if not (DATA / "nuscenes_seq").is_dir():
        pytest.skip("../shared/data/nuscenes_seq is absent")
    train = FolderSource(DATA / "nuscenes_seq", "frame0[0-4]_points.bin")
    assert len(train) == 5
    frame = train[0]
    assert frame.points.shape[1] == 4 and frame.point_labels.shape == (frame.points.shape[0],)
    assert frame.point_labels.max() <= 16
    val = open_source(f"folder:{DATA / 'nuscenes_seq'}:frame05*", get_config("nano-seg"))
    assert len(val) == 1


def test_bad_sources_are_refused_with_the_expected_forms(tmp_path):
    config = get_config("nano-seg")
    with pytest.raises(SourceError, match="expected synthetic"):
        open_source("kitti:/x", config)
    with pytest.raises(SourceError, match="no \\*_points.bin"):
        open_source(f"folder:{tmp_path}", config)
    with pytest.raises(SourceError, match="segmentation config"):
        open_source(f"folder:{tmp_path}", get_config("nano-occ"))


def test_the_default_warm_up_is_the_papers_share_of_the_run():
    """500 iterations of the paper's 84,408 (24 epochs x 3,517 steps at batch 8): the paper's
    length keeps 500, a short run warms up for the same fraction instead of most of itself."""
    from pointocc.train import PAPER_TOTAL_ITERS, scaled_warmup

    assert PAPER_TOTAL_ITERS == 84_408
    assert scaled_warmup(PAPER_TOTAL_ITERS) == 500
    assert scaled_warmup(10 * PAPER_TOTAL_ITERS) == 500  # never longer than the paper's
    assert scaled_warmup(2000) == 12 and scaled_warmup(80) == 0
    s = TrainSettings(iters=2000)
    assert s.warmup(2000) == 12
    assert learning_rate(0, 2000, s) == pytest.approx(1e-5)
    assert learning_rate(12, 2000, s) == pytest.approx(2e-4)  # the peak after 12, not 500
    assert TrainSettings(iters=2000, warmup_iters=500).warmup(2000) == 500  # given: kept
