"""Run under torchrun (gloo) by tests/test_distributed_cluster.py: the rank-agreement helpers of
geosem/train/ranks.py; writes what each rank saw to <out>/rank<r>.json."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch.distributed as dist  # noqa: E402

from geosem.train import ranks  # noqa: E402


def _error(fn) -> str:
    try:
        fn()
    except Exception as e:  # noqa: BLE001 (recorded for the test)
        return f"{type(e).__name__}: {e}"
    return ""


def main(out: Path) -> None:
    dist.init_process_group("gloo")
    r = dist.get_rank()

    def fails_on_main():
        raise ValueError("rank 0 says no")

    seen = {
        "on_main": ranks.on_main(lambda: f"chosen by rank {dist.get_rank()}"),
        "on_main_error": _error(lambda: ranks.on_main(fails_on_main)),
        "shared_ok": _error(lambda: ranks.check_shared_dir(out / "shared")),
        "not_shared": _error(lambda: ranks.check_shared_dir(out / f"local{r}")),  # a node-local folder each
        "same": _error(lambda: ranks.assert_same("the step", 7)),
        "differ": _error(lambda: ranks.assert_same("the step", 7 + r)),
        "max": ranks.max_over_ranks([float(r), -float(r)], __import__("torch").device("cpu")),
        "leftovers": sorted(p.name for p in (out / "shared").iterdir()),
    }
    (out / f"rank{r}.json").write_text(json.dumps(seen))
    dist.destroy_process_group()


if __name__ == "__main__":
    out = Path(sys.argv[1])
    for d in ("shared", "local0", "local1"):
        (out / d).mkdir(parents=True, exist_ok=True)
    main(out)
