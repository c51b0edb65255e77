"""Run under torchrun by tests/test_distributed_cluster.py: 3 toy steps, step 2's loss is NaN."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402
from _train_toy import toy_config  # noqa: E402

from devices import dist_env  # noqa: E402
from geosem.train.fit import fit  # noqa: E402
from geosem.train.loop import Trainer  # noqa: E402
from geosem.train.runlog import setup_text_log  # noqa: E402
from geosem.train.toy import ToyModel  # noqa: E402


class NaNAtStep2(ToyModel):
    calls = 0

    def loss(self, pred, batch):
        out = super().loss(pred, batch)
        NaNAtStep2.calls += 1
        if NaNAtStep2.calls == 2:
            out = {k: v * float("nan") for k, v in out.items()}
        return out


def main(run: Path) -> None:
    run.mkdir(parents=True, exist_ok=True)
    setup_text_log(run, dist_env().is_main)
    torch.manual_seed(0)
    cfg = toy_config("train.max_steps=3", "train.global_batch=4", "train.val_every=-1", "train.log_every=1",
                     "train.image_every=0")
    fit(Trainer(cfg, run, model=NaNAtStep2()))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
