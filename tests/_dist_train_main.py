"""Run under torchrun by tests/test_distributed_train.py: a few toy steps, then dump params + ids."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402
from _train_toy import make_trainer, params  # noqa: E402
from safetensors.torch import save_file  # noqa: E402

from geosem.train.fit import fit  # noqa: E402
from geosem.train.toy import ToyModel  # noqa: E402

ARGS = ["train.max_steps=4", "train.val_every=2", "train.ckpt_every=0", "run.deterministic=true",
        "train.lr=0.01", "train.val_max_samples=0"]


class Recording(ToyModel):
    def __init__(self):
        torch.manual_seed(0)
        super().__init__()
        self.seen: list[str] = []

    def loss(self, pred, batch):
        self.seen += list(batch["sample_id"])
        return super().loss(pred, batch)


def main(out: str) -> None:
    model = Recording()
    tr = make_trainer(Path(out) / "run", *ARGS, model=model)
    fit(tr)
    r = tr.acc.process_index
    if r == 0:
        save_file(params(tr), str(Path(out) / "params.safetensors"))
    (Path(out) / f"seen_{r}.json").write_text(json.dumps(model.seen))
    (Path(out) / f"val_{r}.json").write_text(json.dumps(tr.state.best_val))


if __name__ == "__main__":
    main(sys.argv[1])
