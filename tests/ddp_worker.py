"""Worker for the DDP test: `torchrun --nproc-per-node 2 tests/ddp_worker.py OUT [PRESET]` trains
PRESET (nano-seg by default) for 3 iterations on 2 CPU processes (gloo), 1 frame each, and rank 0
writes OUT/last.pt."""

import sys

from pointocc.data.sources import open_source
from pointocc.train import Trainer, TrainSettings
from pointocc_runtime.config import get_config


def config(preset: str = "nano-seg"):
    """The preset with drop path off: its random masks come from each process's own RNG
    stream, so only without it can 2 processes x 1 frame equal 1 process x 2 frames."""
    return get_config(preset).replace(drop_path_rate=0.0)


SETTINGS = TrainSettings(iters=3, batch=1, warmup_iters=1, seed=0, log_every=1)

if __name__ == "__main__":
    cfg = config(*sys.argv[2:3])
    Trainer(cfg, open_source("synthetic:4", cfg), sys.argv[1], SETTINGS).fit()
