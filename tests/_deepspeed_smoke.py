"""Run by tests/test_distributed_deepspeed.py: ZeRO-2 + torch_autocast bf16 on the CPU, 3 steps."""

import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    import importlib

    import deepspeed

    ds_torch = importlib.import_module("deepspeed.comm.torch")  # (deepspeed.comm.torch is torch)

    # DeepSpeed's CPU back end JIT-compiles a C++ shared-memory all-reduce (a minute of g++, and
    # a stale lock if killed); one process does not need it
    ds_torch.build_shm_op = lambda: None
    from geosem.train.toy import ToyDataset, ToyModel

    torch.manual_seed(0)
    model = ToyModel()
    frozen = model.encoder.weight.detach().clone()
    cfg = json.loads((ROOT / "launch" / "deepspeed_zero2.json").read_text())
    cfg.update(train_micro_batch_size_per_gpu=4, gradient_accumulation_steps=1)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    deepspeed.init_distributed(dist_backend="gloo")
    engine, _, _, _ = deepspeed.initialize(model=model, optimizer=opt, config=cfg)
    ds = ToyDataset("train")
    from geosem.data.sample import collate

    losses = []
    for step in range(3):
        batch = collate([ds[4 * step + i] for i in range(4)])
        pred = engine(batch)
        out = engine.module.loss({k: v.float() for k, v in pred.items()}, batch)
        engine.backward(out["total"])
        engine.step()
        losses.append(float(out["total"].detach()))
    enc = engine.module.encoder.weight
    print(json.dumps({"losses": losses, "encoder_dtype": str(enc.dtype),
                      "encoder_unchanged": bool(torch.equal(enc.detach().cpu(), frozen)),
                      "head_dtype": str(engine.module.yaw_head.weight.dtype)}))


if __name__ == "__main__":
    main()
