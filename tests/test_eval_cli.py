"""``geosem eval`` on a real tiny GS-FG^2: split names, output folders, run dirs, figures, one forward."""

from __future__ import annotations

import glob
import json
from pathlib import Path

import pytest
import torch

from geosem.cli import main

ROOT = Path(__file__).resolve().parents[1]
SYNTH = Path("data_cache") / "synth_tiny"  # under the working directory tests/conftest.py gives
KITTI = ["data.dataset=kitti", f"data.root={SYNTH / 'KITTI'}", "data.grd_size=[48,160]"]


@pytest.fixture(scope="module")
def run(tmp_path_factory, one_thread):
    """A 2-step tiny run with one validation (so checkpoints/best exists) and validation images."""
    run_dir = tmp_path_factory.mktemp("eval") / "run"
    args = ["train", "--config", "tiny", "--run-dir", str(run_dir), f"data.root={SYNTH / 'VIGOR'}",
            "train.max_steps=2", "train.val_every=2", "train.val_max_samples=4", "train.ckpt_every=0",
            "train.image_every=0", "train.val_images=1"]
    assert main(args) == 0
    return run_dir


def _eval(run_dir: Path, *args: str) -> int:
    return main(["eval", "--checkpoint", str(run_dir), "--ransac", "off", *args])


def test_run_dir_evaluates_best_outside_the_checkpoints(run):
    before = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert _eval(run) == 0
    out = run / "eval" / "best-step_00000002_test_same"
    meta = json.loads((out / "metrics.json").read_text())["meta"]
    assert meta["checkpoint"].endswith("checkpoints/best") and meta["split"] == "test_same"
    assert (out / "no_ransac" / "predictions.csv").is_file()
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == before


def test_kitti_test1_and_test2_land_in_separate_folders(run):
    for split in ("test1", "test2"):
        assert _eval(run, "--split", split, *KITTI) == 0
    assert _eval(run, "--split", "test", "data.area=cross", *KITTI) == 0  # test follows data.area
    one, two = (run / "eval" / f"best-step_00000002_{s}" for s in ("test1", "test2"))
    ids = [{r.split(",")[0] for r in (d / "no_ransac" / "predictions.csv").read_text().splitlines()[1:]}
           for d in (one, two)]
    assert ids[0] and ids[1] and not ids[0] & ids[1]
    assert json.loads((two / "metrics.json").read_text())["meta"]["split_arg"] == "test"  # the last run


def test_unknown_split_lists_the_dataset_splits(run, capsys):
    assert _eval(run, "--split", "test1") == 2
    assert "vigor has the splits train, val, test" in capsys.readouterr().err


def test_viz_writes_sample_figures_and_error_curves(run, tmp_path):
    assert _eval(run, "--viz", "2", "--out", str(tmp_path)) == 0
    pngs = sorted(glob.glob(str(tmp_path / "samples" / "*.png")))
    assert len(pngs) == 2
    for p in pngs + [str(tmp_path / "error_curves.png")]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (tmp_path / "metrics.md").read_text()
    assert "(error_curves.png)" in md and all(f"(samples/{Path(p).name})" in md for p in pngs)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a host without CUDA")
def test_eval_on_an_unusable_device_stops(run, capsys):
    assert _eval(run, "run.device=cuda") == 2
    assert "device 'cuda' is unavailable" in capsys.readouterr().err


def test_both_modes_come_from_one_forward_pass(run):
    from geosem.train import build
    from geosem.train.evaluate import load_eval_model, predict_modes

    cfg, acc, model = load_eval_model(run)
    dataset = build.build_dataset(cfg, "test")
    loader = build.eval_loader(cfg, dataset, 1, 0, 2)
    calls = []
    model.register_forward_hook(lambda *a: calls.append(1))
    rows = predict_modes(model, loader, acc, ("no_ransac", "ransac"), 0)
    assert len(loader) > 1 and len(calls) == len(loader)
    assert len(rows["ransac"]) == len(rows["no_ransac"]) == len(dataset)


def test_validation_images_in_tensorboard_are_readable(run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(glob.glob(str(run / "tb" / "*"))[0], size_guidance={"images": 0})
    ea.Reload()
    assert "val/sample_0" in ea.Tags()["images"]
    img = ea.Images("val/sample_0")[-1]
    assert img.step == 2 and img.width >= 400 and img.height >= 400


def _ids(out: Path) -> list[str]:
    return [r.split(",")[0] for r in (out / "no_ransac" / "predictions.csv").read_text().splitlines()[1:]]


def test_max_samples_is_one_fixed_subset_for_every_run(run, tmp_path):
    full, a, b = tmp_path / "full", tmp_path / "a", tmp_path / "b"
    assert _eval(run, "--out", str(full)) == 0
    for out in (a, b):
        assert _eval(run, "--out", str(out), "eval.max_samples=3") == 0
    all_ids = _ids(full)
    assert len(all_ids) > 3 and len(_ids(a)) == 3
    assert sorted(_ids(a)) == sorted(_ids(b)) and set(_ids(a)) <= set(all_ids)
    assert len(set(_ids(a))) == 3  # distinct samples
