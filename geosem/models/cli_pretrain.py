"""``geosem pretrain-encoder`` (the command line of :mod:`geosem.models.pretrain`; no torch at import:
``geosem --help`` imports every subcommand module)."""

from __future__ import annotations

import os
from pathlib import Path

HELP = "self-supervised pretraining of the frozen cnn_circ encoder on the training cities"


def add_arguments(p) -> None:
    p.add_argument("--config", required=True,
                   help="training config whose data (root, train cities, sizes) to use")
    p.add_argument("--out", required=True,
                   help="output folder (encoder.safetensors, pretrain.json, state.pt)")
    p.add_argument("--steps", type=int, default=1500, help="optimizer steps (default 1500)")
    p.add_argument("--batch", type=int, default=16, help="panoramas and tiles per step, each (default 16)")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate, cosine to 0 (default 1e-3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the init and of every draw (default 0)")
    p.add_argument("--ckpt-every", type=int, default=250, help="steps between resumable states (default 250)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides (data.root=...)")


def run(args) -> int:
    import torch

    from geosem.config import load_config
    from geosem.models.pretrain import pretrain

    torch.set_num_threads(max(1, int(os.environ.get("OMP_NUM_THREADS", "0") or 0) or torch.get_num_threads()))
    cfg = load_config(args.config, list(args.overrides))
    pretrain(cfg, Path(args.out), args.steps, args.batch, args.lr, args.seed, args.ckpt_every)
    return 0
