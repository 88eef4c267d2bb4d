"""The `pointocc` command line: one entry point, one module per family of commands.

    info.py      info (a config, a model directory or a recording), demo
    deploy.py    export, infer, parity, bench, tune
    learn.py     train, eval
    predict.py   predict (a whole source, serially or on Ray workers)
    pictures.py  render, plot
    stream.py    stream
    options.py   the option types and groups several commands share
    recording.py the options and glue of recordings (--bag, columns, --out-mcap)

Each family module owns its commands' arguments (`add_parsers`) next to their code. Commands
import what they need when they run, so the ones that only need the runtime never import torch.
"""

from __future__ import annotations

import argparse
import os
import sys

from pointocc_runtime.config import ConfigError
from pointocc_runtime.preprocess import PointsError

from .. import __version__
from . import deploy, info, learn, pictures, predict, stream

#: The families in the order `pointocc --help` lists their commands.
FAMILIES = (info, deploy, learn, predict, pictures, stream)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pointocc", description="PointOcc: faithful PyTorch model, ONNX export and runtime."
    )
    parser.add_argument("--version", action="version", version=f"pointocc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for family in FAMILIES:
        family.add_parsers(sub)
    return parser


#: The extra that provides each optional module a command may import.
EXTRAS = {
    "torch": "torch",
    "onnx": "export",
    "onnxscript": "export",
    "matplotlib": "plot",
    "onnxruntime_ep_openvino": "openvino",
    "rosbags": "ros",
    "mcap": "ros",
    "ray": "cluster",
}


#: Commands whose torch is the exporter's (torch + onnx + onnxscript).
EXPORTING = ("export", "parity", "demo", "bench")


def missing_extra(err: ModuleNotFoundError, command: str) -> str | None:
    """The install line for a missing optional module, or None if it is not one of ours."""
    top = (err.name or "").split(".")[0]
    extra = EXTRAS.get(top)
    if extra is None:
        return None
    if extra == "torch" and command in EXPORTING:
        extra = "export"
    return (
        f"`pointocc {command}` needs {top}, which is not installed: "
        f"pip install 'pointocc[{extra}]' (the base install runs infer, bench, stream and "
        "info --model)"
    )


def _fail(command: str, err: BaseException) -> int:
    first, *rest = str(err).splitlines() or [type(err).__name__]
    print(f"pointocc {command}: error: {first}", file=sys.stderr)
    for line in rest:
        print(f"  {line.strip()}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ModuleNotFoundError as err:
        hint = missing_extra(err, args.command)
        if hint is None or os.environ.get("POINTOCC_DEBUG"):
            raise
        return _fail(args.command, RuntimeError(hint))
    except (ConfigError, PointsError, OSError, ValueError, RuntimeError) as err:
        if os.environ.get("POINTOCC_DEBUG"):
            raise
        return _fail(args.command, err)
    except Exception as err:  # onnxruntime's own exception types derive from Exception only
        if not type(err).__module__.startswith("onnxruntime") or os.environ.get("POINTOCC_DEBUG"):
            raise
        return _fail(args.command, RuntimeError(f"onnxruntime: {err}"))
    except KeyboardInterrupt:
        print(f"pointocc {args.command}: interrupted", file=sys.stderr)
        return 130
