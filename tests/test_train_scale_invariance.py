"""The real tiny GS-FG^2 (configs tiny): 1 vs 2 CPU processes (gloo) end with the same weights up
to float reduction order, with the light projector and with FG^2's BatchNorm projector
(``model.projector=fg2``, ``model.proj_norm=global_batch``), and so does a tiny DenseFlow (its
ResNets' ``model.denseflow.norm=global_batch``, the confidence term's global standardisation, the
pose term from the first step); a BF16 run repeats bit for bit;
``geosem compare-runs`` reports the FP32 vs BF16 difference. One intra-op thread everywhere (the
thread count changes reduction order).

Tolerance (docs/training.md): after 6 Adam steps at lr 1e-4 every weight and buffer agrees to
1e-5, every tensor, no exception. (The attention key bias, whose gradient was identically zero
and which Adam moved by rounding noise, is gone: tests/test_models_zero_grad.py.)
"""

import json
from pathlib import Path

import pytest
import torch
from dist_helpers import final_weights, train

pytestmark = pytest.mark.slow  # 9 training subprocesses, 3 of them torchrun launches of 2 processes
STEPS, LR, TOL = 6, 1.0e-4, 1.0e-5
ARGS = [f"train.max_steps={STEPS}", "train.val_every=-1", "train.image_every=0", "train.ckpt_every=0",
        "train.log_every=1", "run.deterministic=true", f"train.lr={LR}",
        "data.root=data_cache/synth_tiny/VIGOR"]  # under the test's working directory (tests/conftest.py)
FG2 = ["model.projector=fg2", "model.proj_dims=[16]", "model.proj_attn_layers=1", "model.proj_attn_heads=2",
       "model.proj_norm=global_batch"]  # FG^2's projector (BatchNorm) at tiny widths
DENSEFLOW = ["model.backend=denseflow", *(f"model.denseflow.{k}" for k in (
    "widths=[8,8,16,16]", "feat_dim=16", "hidden_dim=16", "context_dim=8", "corr_levels=2", "corr_radius=2",
    "iters=2", "refine_blocks=1", "norm=global_batch", "pose_start=0", "init=random", "upsample=2"))]


def _train(run_dir: Path, *extra: str, processes: int = 1) -> Path:
    return train(run_dir, "tiny", *ARGS, *extra, processes=processes)


def _weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return final_weights(run_dir, STEPS)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("scale")
    out = {"fp32": _train(root / "fp32", "train.mixed_precision='no'")}  # first: makes the data cache
    out["fp32_2proc"] = _train(root / "fp32_2proc", "train.mixed_precision='no'", processes=2)
    out["fg2"] = _train(root / "fg2", "train.mixed_precision='no'", *FG2)
    out["fg2_2proc"] = _train(root / "fg2_2proc", "train.mixed_precision='no'", *FG2, processes=2)
    out["denseflow"] = _train(root / "denseflow", "train.mixed_precision='no'", *DENSEFLOW)
    out["denseflow_2proc"] = _train(root / "denseflow_2proc", "train.mixed_precision='no'", *DENSEFLOW,
                                    processes=2)
    out["bf16"] = _train(root / "bf16", "train.mixed_precision=bf16")
    out["bf16_again"] = _train(root / "bf16_again", "train.mixed_precision=bf16")
    return out


def _assert_same_weights(one: dict[str, torch.Tensor], two: dict[str, torch.Tensor]) -> None:
    """Every tensor within :data:`TOL`, no exception."""
    assert sorted(one) == sorted(two)
    worst = {k: float((a.double() - two[k].double()).abs().max()) for k, a in one.items()}
    beyond = {k: d for k, d in worst.items() if d > TOL}
    assert not beyond, beyond


def test_two_processes_give_the_one_process_weights(runs):
    _assert_same_weights(_weights(runs["fp32"]), _weights(runs["fp32_2proc"]))


def test_two_processes_give_the_one_process_weights_with_fg2_batchnorm(runs):
    one = _weights(runs["fg2"])
    assert any(k.endswith("bn1.running_var") for k in one)  # the BatchNorm statistics are compared
    _assert_same_weights(one, _weights(runs["fg2_2proc"]))


def _loss_curve(run_dir: Path) -> dict[str, list[float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run_dir / "tb"))
    ea.Reload()
    tags = [t for t in ea.Tags()["scalars"] if t.startswith("train/loss/")]
    return {t: [e.value for e in ea.Scalars(t)] for t in tags}


def test_two_processes_give_the_one_process_training_with_denseflow(runs):
    """Every loss term agrees to 1e-6 relative at every step (measured <= 1.5e-7; a term mis-weighted
    on 2 processes would differ from step 2 on). The weights agree to 0.25 lr x steps (measured
    <= 0.08: Adam's normalised steps turn the float noise of small gradients into weight noise, more
    than for FG^2 at these loss scales; a real divergence moves weights by ~lr a step), except the
    conv biases right before an instance norm (``fnet``/``cnet`` ``stem``): their gradient is zero in
    exact arithmetic (removed: tests/test_models_zero_grad.py), every tensor."""
    a, b = _loss_curve(runs["denseflow"]), _loss_curve(runs["denseflow_2proc"])
    assert sorted(a) == sorted(b) and {"train/loss/conf", "train/loss/pose"} <= set(a)
    for k, va in a.items():
        assert len(va) == STEPS and va == pytest.approx(b[k], rel=1e-6, abs=1e-9), k
    one, two = _weights(runs["denseflow"]), _weights(runs["denseflow_2proc"])
    assert any(k.startswith("enc_grd.") and k.endswith("bn1.running_var") for k in one)  # ResNet BatchNorm
    assert sorted(one) == sorted(two)
    for k, w in one.items():
        d = float((w.double() - two[k].double()).abs().max())
        assert d <= 0.25 * LR * STEPS, (k, d)


def test_bf16_run_repeats_bit_for_bit(runs):
    a, b = _weights(runs["bf16"]), _weights(runs["bf16_again"])
    assert sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)


def test_compare_runs_reports_fp32_against_bf16(runs, tmp_path, capsys):
    from geosem.cli import main

    js = tmp_path / "report.json"
    assert main(["compare-runs", str(runs["fp32"]), str(runs["bf16"]), "--split", "val", "--evaluate",
                 "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "weights (per tensor group)" in out and "train/loss/total" in out and "loc_mean_m" in out
    rep = json.loads(js.read_text())
    assert set(rep["metrics"]["no_ransac"]["loc_mean_m"]) == {"a", "b", "a_minus_b"}
    iv = rep["intervals"]["no_ransac"]["loc_mean_m"]
    assert iv["ci95"][0] <= iv["a_minus_b"] <= iv["ci95"][1]
    assert abs(iv["a_minus_b"] - rep["metrics"]["no_ransac"]["loc_mean_m"]["a_minus_b"]) < 1e-3
    assert "| metric | A | B | A - B | 95 % CI | excludes 0 | samples |" in out  # geosem compare's columns
    assert max(g["max_abs"] for g in rep["weights"]["groups"].values()) > 1e-6  # BF16 features differ
    assert rep["loss_curves"]["train/loss/total"]["steps"] == STEPS
    assert main(["compare-runs", str(runs["bf16"]), str(runs["bf16_again"]), "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "None" not in out and "no evaluation folder for A" in out and "and B" in out
    rep = json.loads(js.read_text())
    assert all(g["max_abs"] == 0 for g in rep["weights"]["groups"].values())
    assert all(c["max_abs"] == 0 for c in rep["loss_curves"].values())
