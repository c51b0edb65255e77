"""The CPU-sized KITTI configs (FG^2's KITTI geometry: front half-grid over 99 m) train two steps
on the synthetic KITTI set (docs/synthetic.md), and their ground fields are the front half-grid."""

from __future__ import annotations

import pytest

from geosem.cli import main
from geosem.config import load_config

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory):
    from geosem.data.synth.generate import generate

    out = tmp_path_factory.mktemp("synth_kitti")
    generate("tiny", out, seed=0, datasets="kitti", progress=False)
    return out / "KITTI"


@pytest.mark.parametrize("name", ["synth_kitti_gs_fg2", "synth_kitti_fg2_dagger"])
def test_cpu_kitti_config_trains_two_steps(name, kitti_root, tmp_path):
    g = load_config(name).model.grid
    assert (g.n, g.extent, g.front_only, g.z_min, g.z_max) == (21, 49.5, True, -12.5, 12.5)
    run = tmp_path / "run"
    args = ["train", "--config", name, "--run-dir", str(run), f"data.root={kitti_root}",
            "data.grd_size=[48,160]", "data.sat_size=[64,64]", "data.num_workers=0", "train.global_batch=2",
            "train.max_steps=2", "train.val_every=-1", "train.image_every=0", "train.ckpt_every=0",
            "train.progress=false"]
    assert main(args) == 0
    assert (run / "checkpoints").is_dir()
