"""Run under torchrun (2 CPU processes, gloo) with ACCELERATE_USE_DEEPSPEED=true by
tests/test_distributed_deepspeed.py: the real trainer (Trainer + fit) under DeepSpeed ZeRO-2.

    _deepspeed_smoke.py OUT full     # run A: 6 steps, a NaN loss on rank 0 at step 2; run B: stops at step 3
    _deepspeed_smoke.py OUT resume   # run C: resumes B's step-3 checkpoint in a fresh process, to step 6

Every process writes ``OUT/<phase>_rank<r>.json``: per step the trainable weights' digest, the
learning rate and the engine's gradient norm; the engine's skipped steps; the dtypes of every
floating tensor that went through a torch.distributed reduction (the gradient communication).
"""

import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402
import torch.distributed as tdist  # noqa: E402

COMM_DTYPES: dict[str, int] = {}


def _record(name):
    fn = getattr(tdist, name)

    def wrapped(*args, **kwargs):
        for a in list(args) + list(kwargs.values()):
            for t in (a if isinstance(a, (list, tuple)) else [a]):
                if torch.is_tensor(t) and t.is_floating_point():
                    key = f"{name}:{t.dtype}"
                    COMM_DTYPES[key] = COMM_DTYPES.get(key, 0) + t.numel()
        return fn(*args, **kwargs)

    setattr(tdist, name, wrapped)


for _name in ("all_reduce", "reduce", "reduce_scatter", "reduce_scatter_tensor", "all_reduce_coalesced"):
    _record(_name)

from _train_toy import make_trainer  # noqa: E402

from geosem.train.fit import fit  # noqa: E402
from geosem.train.toy import ToyModel  # noqa: E402

STEPS, NAN_STEP = 6, 2
ARGS = [f"train.max_steps={STEPS}", "train.val_every=3", "train.ckpt_every=3", "train.keep_last=0",
        "train.lr=0.01", "train.lr_schedule=cosine", "train.warmup_steps=2",
        "train.grad_clip=0.5", "train.val_max_samples=8", "train.log_every=1"]


class NaNOnRank0(ToyModel):
    """The toy model whose loss is NaN on rank 0 only, at global step ``NAN_STEP`` (1-based)."""

    def __init__(self):
        torch.manual_seed(0)
        super().__init__()

    def loss(self, pred, batch):
        out = super().loss(pred, batch)
        step = round(float(batch.get("_progress", 1.0)) * STEPS) + 1
        if self.training and step == NAN_STEP and int(os.environ.get("RANK", "0")) == 0:
            out = {**out, "total": out["total"] * float("nan")}
        return out


def digest(tr) -> list[float]:
    return [float(v.double().sum()) + float((v.double() ** 2).sum()) for _, v in
            sorted(tr.unwrapped.trainable_state_dict().items())]


def run(run_dir: Path, resume=None, stop_at_step: int = 0) -> dict:
    tr = make_trainer(run_dir, *ARGS, model=NaNOnRank0(), resume=resume, stop_at_step=stop_at_step)
    trace = []
    step = tr._step

    def traced(it):
        out = step(it)
        trace.append({"step": tr.state.global_step + 1, "digest": digest(tr), "grad_norm": tr.grad_norm,
                      "lr": tr.scheduler.get_last_lr()[0], "bad": out[1]})
        return out

    tr._step = traced
    code = fit(tr)
    opt = tr.model.optimizer
    return {"code": code, "trace": trace, "skipped_steps": int(tr.model.skipped_steps),
            "bad_total": tr.state.bad_total, "engine": tr.engine, "zero_stage": tr.zero_stage,
            "gradient_clipping": float(tr.model.gradient_clipping()),
            "communication_data_type": str(opt.communication_data_type),
            "ipg_bucket_dtypes": sorted(str(d) for d in getattr(opt, "ipg_buckets", {})),
            "optimizer_class": type(tr.model.basic_optimizer).__name__,
            "lr_scheduler": type(tr.model.lr_scheduler).__name__,
            "weights_dtype": sorted({str(p.dtype) for p in tr.unwrapped.parameters()}),
            "trainable_numel": sum(p.numel() for p in tr.unwrapped.parameters() if p.requires_grad),
            "deepspeed_imported": "deepspeed" in sys.modules}


def main(out: str, phase: str) -> None:
    out = Path(out)
    rank = int(os.environ["RANK"])
    if phase == "full":
        res = {"A": run(out / "A")}
        res["B"] = run(out / "B", stop_at_step=3)
    else:
        res = {"C": run(out / "C", resume=out / "B" / "checkpoints" / "step_00000003")}
    res["comm_dtypes"] = COMM_DTYPES
    (out / f"{phase}_rank{rank}.json").write_text(json.dumps(res))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
