"""How the zoo's files are made: `python -m pointocc.zoo_build pack | add | rebuild | verify`.

    pack CKPT OUT          the weights of a training checkpoint, alone, as OUT (prints sha256)
    add NAME --run RUN --threads T -- TRAIN ARGS
                           NAME.pt packed from RUN/last.pt, evaluated on the held-out generated
                           scenes, and its record NAME.json, into the zoo
    rebuild NAME --out RUN train again with the record's command, seed and thread count, pack
                           RUN/NAME.pt and compare its sha256 with the record's
    verify [NAME ...]      each weights file against its sha256, loaded strictly into its
                           config; with --scores the held-out scores evaluated again

A packed file is {"state_dict", "config"} and nothing else. torch.save names the archive inside
the zip after the file it writes to, so the bytes are serialised in memory (the archive then is
always "archive") and written atomically: one set of weights gives one sha256, whatever the file
is called. Training is deterministic for a given torch build, thread count and CPU (the data
order, augmentation and drop path are seeded; see train.py), so the same command gives the same
bytes there; zoo/README.md says where that was checked.
"""

from __future__ import annotations

import argparse
import io
import json
import platform
import shlex
import sys
from pathlib import Path
from typing import Any

from pointocc_runtime.io import write_atomic
from pointocc_runtime.model_dir import sha256_file

from .zoo import ZooError, ZooModel, zoo_dir, zoo_model, zoo_names

#: The held-out sets every record scores: the 8 scenes `pointocc train` validates on, and 32.
HELD_OUT = ("synthetic:8", "synthetic:32")


def pack(checkpoint: str | Path, out: str | Path) -> str:
    """Write `checkpoint`'s shipped weights and config, nothing else, to `out`; its sha256.

    Raises:
        CheckpointError: `checkpoint` is not a checkpoint of this toolkit (with its config).
    """
    import torch

    from .model import CheckpointError, load_checkpoint
    from .model.pointocc import read_payload

    payload = read_payload(checkpoint)
    if "config" not in payload:
        raise CheckpointError(f"{checkpoint} holds no config; pack a `pointocc train` checkpoint")
    model = load_checkpoint(str(checkpoint))  # strict: the weights fit the config they name
    state = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    buffer = io.BytesIO()
    torch.save({"state_dict": state, "config": model.config.to_json()}, buffer)
    data = buffer.getvalue()
    write_atomic(out, lambda tmp: Path(tmp).write_bytes(data))
    return sha256_file(out)


def held_out_scores(weights: str | Path, data: str, log=lambda s: None) -> dict[str, Any]:
    """`pointocc eval --checkpoint WEIGHTS --data DATA` on the held-out split, as a record entry."""
    from .data.sources import open_source
    from .evaluate import eval_document, evaluate
    from .model import load_checkpoint

    model = load_checkpoint(str(weights)).eval()
    source = open_source(data, model.config, "val")
    doc = eval_document(evaluate(model, source, log=log), model.config.task)
    entry = {
        "data": data, "split": "val", "frames": len(source), "tta": 1,
        "command": f"pointocc eval --checkpoint zoo/{Path(weights).name} --data {data}",
        "miou": doc["miou"], "iou": doc["iou"],
    }  # fmt: skip
    if "geometry_iou" in doc:
        entry["geometry_iou"] = doc["geometry_iou"]
    return entry


def software() -> dict[str, str]:
    """The versions and the CPU the bytes of a training run depend on."""
    import numpy as np
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "torch": torch.__version__, "numpy": np.__version__,
        "python": platform.python_version(), "cpu": cpu,
    }  # fmt: skip


def add(
    name: str, run: Path, train_argv: list[str], threads: int, wall_s: float | None = None,
    folder: Path | None = None, held_out_data: tuple[str, ...] = HELD_OUT, log=print,
) -> dict[str, Any]:  # fmt: skip
    """Pack RUN/last.pt into the zoo as NAME.pt, score it on `held_out_data` (default
    `HELD_OUT`) and write NAME.json.

    Raises:
        ZooError: the run's checkpoint was not trained with `train_argv`'s config and seed.
    """
    import torch

    from .cli import build_parser
    from .model.pointocc import read_payload

    folder = folder or zoo_dir()
    args = build_parser().parse_args(["train", *train_argv, "--out", str(run)])
    payload = read_payload(run / "last.pt")
    settings = json.loads(payload.get("settings", "{}"))
    trained = json.loads(payload["config"])["name"]
    if trained != args.config or settings.get("seed") != args.seed:
        raise ZooError(f"{run}/last.pt was trained with --config {trained} --seed "
                       f"{settings.get('seed')}, not the given --config {args.config} --seed "
                       f"{args.seed}")  # fmt: skip
    if settings.get("iters") is None and settings.get("epochs") != args.epochs:
        raise ZooError(f"{run}/last.pt was trained for {settings.get('epochs')} epochs, not "
                       f"the given --epochs {args.epochs}")  # fmt: skip
    weights = folder / f"{name}.pt"
    sha = pack(run / "last.pt", weights)
    log(f"packed {run}/last.pt -> {weights} ({weights.stat().st_size:,} bytes, sha256 {sha})")
    torch.set_num_threads(1)
    held_out = []
    for data in held_out_data:
        entry = held_out_scores(weights, data)
        log(f"  {data}: mIoU {100 * entry['miou']:.2f}%")
        held_out.append(entry)
    from .model import load_checkpoint

    parameters = sum(p.numel() for p in load_checkpoint(str(weights)).parameters())  # no buffers
    record = {
        "name": name, "config": args.config, "weights": weights.name, "sha256": sha,
        "bytes": weights.stat().st_size, "parameters": parameters,
        "train_data": args.data, "seed": args.seed, "train_argv": list(train_argv),
        "command": f"OMP_NUM_THREADS={threads} pointocc train {shlex.join(train_argv)} --out RUN",
        "pack": f"python -m pointocc.zoo_build pack RUN/last.pt RUN/{name}.pt",
        "threads": threads, **software(), "train_wall_s": wall_s, "held_out": held_out,
    }  # fmt: skip
    text = json.dumps(record, indent=2) + "\n"
    write_atomic(folder / f"{name}.json", lambda tmp: Path(tmp).write_text(text))
    log(f"wrote {folder / (name + '.json')}")
    return record


def rebuild(model: ZooModel, out: Path, log=print) -> bool:
    """Train `model` again with its record's command, seed and threads into `out`, pack
    OUT/NAME.pt and compare its sha256 with the record's (True: the same bytes)."""
    import torch

    from .cli import main

    record = model.record
    here = software()
    for key in ("torch", "numpy", "cpu"):
        if here[key] != record.get(key):
            log(f"note: {key} here is {here[key]}, the record's {record.get(key)}: the bytes are "
                "known to repeat on the recorded software and CPU only")  # fmt: skip
    torch.set_num_threads(record["threads"])
    log(f"rebuilding {model.name}: {record['command'].replace('RUN', str(out))}")
    rc = main(["train", *record["train_argv"], "--out", str(out)])
    if rc != 0:
        raise ZooError(f"the training command of {model.name} failed (exit code {rc})")
    sha = pack(out / "last.pt", out / f"{model.name}.pt")
    same = sha == model.sha256
    verdict = "the same bytes as" if same else "DIFFERENT bytes from"
    log(f"{out / (model.name + '.pt')}: sha256 {sha}, {verdict} zoo/{model.weights_file.name}")
    return same


def verify(model: ZooModel, scores: bool = False, log=print) -> bool:
    """The weights against their sha256 (ZooError if not), loaded strictly into their config;
    with `scores`, the held-out scores evaluated again against the record (True: within 0.05
    points of mIoU, what another CPU's rounding may flip)."""
    loaded = model.load()
    if loaded.config != model.config:
        raise ZooError(f"{model.weights_file} holds a {loaded.config.name} model, its record "
                       f"says {model.config.name}")  # fmt: skip
    log(f"{model.name}: sha256 {model.sha256[:16]}... matches, loads strictly into "
        f"{model.config.name}")  # fmt: skip
    if not scores:
        return True
    ok = True
    for entry in model.record["held_out"]:
        again = held_out_scores(model.weights, entry["data"])
        close = abs(again["miou"] - entry["miou"]) <= 5e-4
        ok &= close
        log(f"  {entry['data']}: mIoU {100 * again['miou']:.2f}% against the recorded "
            f"{100 * entry['miou']:.2f}% ({'ok' if close else 'DIFFERENT'})")  # fmt: skip
    return ok


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m pointocc.zoo_build",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("pack", help="a training checkpoint's weights alone")
    p.add_argument("checkpoint", help="a `pointocc train` checkpoint (RUN/last.pt)")
    p.add_argument("out", help="the weights file to write")
    p = sub.add_parser("add", help="pack a run into the zoo, score it, write its record")
    p.add_argument("name", help="the zoo model's name (its preset's, e.g. nano-occ)")
    p.add_argument("--run", required=True, type=Path, help="the run's --out folder")
    p.add_argument("--threads", required=True, type=int, help="torch threads the run trained on")
    p.add_argument("--wall-s", type=float, default=None, help="the run's wall time, seconds")
    p = sub.add_parser("rebuild", help="train a zoo model again and compare the bytes")
    p.add_argument("name", help="the zoo model")
    p.add_argument("--out", required=True, type=Path, help="the run's folder")
    p = sub.add_parser("verify", help="check the weights (and with --scores the scores)")
    p.add_argument("names", nargs="*", help="zoo models (default: all)")
    p.add_argument("--scores", action="store_true", help="evaluate the held-out scores again")
    argv = list(sys.argv[1:] if argv is None else argv)
    train_argv = argv[argv.index("--") + 1 :] if "--" in argv else []
    args = parser.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    if args.command == "add" and not train_argv:
        parser.error("add NAME --run RUN --threads T -- TRAIN OPTIONS: give the run's train "
                     "options after --")  # fmt: skip
    try:
        if args.command == "pack":
            print(pack(args.checkpoint, args.out))
            return 0
        if args.command == "add":
            add(args.name, args.run, train_argv, args.threads, args.wall_s)
            return 0
        if args.command == "rebuild":
            return 0 if rebuild(zoo_model(args.name), args.out) else 1
        names = args.names or zoo_names()
        return 0 if all([verify(zoo_model(n), args.scores) for n in names]) else 1
    except (OSError, ValueError) as err:
        print(f"zoo_build {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
