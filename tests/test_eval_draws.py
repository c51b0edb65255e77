"""Evaluation's solver draws are per sample, keyed by ``(eval.seed, dataset index, mode)``: one
checkpoint gives the same per-sample rows at ``eval.batch_size`` 1, 3 and 16 and on 2 gloo
processes, with and without RANSAC; the solvers themselves give a sample the same pose alone or
inside any batch when each sample has its own generator."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from geosem.cli import main
from geosem.losses.reduce import sample_generators
from geosem.pose.ransac import ransac_pose
from geosem.pose.sampling import draw_rounds

ROOT = Path(__file__).resolve().parents[1]
SYNTH = Path("data_cache") / "synth_tiny" / "VIGOR"  # under the working directory tests/conftest.py gives
MODES = ("no_ransac", "ransac")


def _problem(b: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    P = torch.rand(b, 30, 25, generator=g) ** 6
    xy_sat = (torch.rand(b, 30, 2, generator=g) - 0.5) * 40
    xy_grd = (torch.rand(b, 25, 2, generator=g) - 0.5) * 40
    return P, xy_sat, xy_grd


@pytest.mark.parametrize("sampler", ["head_tail", "gumbel"])
@pytest.mark.parametrize("minimal_sets", ["weighted", "uniform"])
def test_ransac_pose_of_a_sample_does_not_depend_on_its_batch(sampler, minimal_sets):
    P, xs, xg = _problem(5)
    seeds = torch.tensor([3, 1, 4, 1, 5]) * 1000 + torch.arange(5)
    kw = dict(
        rounds=3, matches=40, hypotheses=7, sampler=sampler, minimal_sets=minimal_sets, chunk_elems=600
    )  # several chunks that cut across samples
    together, ok = ransac_pose(P, xs, xg, generator=sample_generators(seeds, "cpu"), **kw)
    for i in (0, 2, 4):
        alone, ok1 = ransac_pose(
            P[i : i + 1],
            xs[i : i + 1],
            xg[i : i + 1],
            generator=sample_generators(seeds[i : i + 1], "cpu"),
            **kw,
        )
        assert torch.equal(alone.t[0], together.t[i]) and torch.equal(alone.R[0], together.R[i])
        assert bool(ok1[0]) == bool(ok[i])
    other, _ = ransac_pose(P, xs, xg, generator=sample_generators(seeds + 1, "cpu"), **kw)
    assert not torch.equal(other.t, together.t)  # the seeds matter


def test_draw_rounds_redraw_keeps_per_sample_streams():
    """The rare ``gumbel`` redraw of an unresolved ``head_tail`` race draws from the sample's own
    generator: a concentrated tail (few tail events) forces it for some samples."""
    from geosem.pose.sampling import column_head, head_tail_rounds

    P = torch.rand(4, 30, 25, generator=torch.Generator().manual_seed(1)) * 1e-4
    P[0::2, 0], P[0::2, 1] = 1.0, 0.5  # samples 0, 2: the head holds the mass; 1, 3: a wide tail
    seeds = torch.arange(4) + 77
    kw = dict(num=20, rounds=2, sampler="head_tail", head_per_col=2, tail_draws=4)
    _, resolved = head_tail_rounds(
        P.reshape(4, -1), column_head(P, 2), 20, 2, 4, sample_generators(seeds, "cpu")
    )
    assert resolved.tolist() == [True, False, True, False]  # samples 1 and 3 are redrawn
    together = draw_rounds(P, generator=sample_generators(seeds, "cpu"), **kw)
    for i in range(4):
        alone = draw_rounds(P[i : i + 1], generator=sample_generators(seeds[i : i + 1], "cpu"), **kw)
        assert torch.equal(alone[0], together[i])


# ---- one checkpoint, evaluated at several batch sizes and on 2 processes -------------------------
@pytest.fixture(scope="module")
def ckpt(tmp_path_factory, one_thread):
    run_dir = tmp_path_factory.mktemp("draws") / "run"
    assert (
        main(
            [
                "train",
                "--config",
                "tiny",
                "--run-dir",
                str(run_dir),
                f"data.root={SYNTH}",
                "train.max_steps=2",
                "train.val_every=-1",
                "train.ckpt_every=0",
                "train.image_every=0",
            ]
        )
        == 0
    )
    return run_dir / "checkpoints" / "step_00000002"


def _rows(out: Path) -> dict[str, list[str]]:
    return {m: (out / m / "predictions.csv").read_text().splitlines() for m in MODES}


def _eval(ckpt: Path, out: Path, batch: int, *extra: str) -> dict[str, list[str]]:
    assert (
        main(
            [
                "eval",
                "--checkpoint",
                str(ckpt),
                "--split",
                "train",
                "--ransac",
                "both",
                "--out",
                str(out),
                f"eval.batch_size={batch}",
                *extra,
            ]
        )
        == 0
    )
    return _rows(out)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # a torchrun launch of 2 evaluation processes
def test_rows_do_not_depend_on_batch_size_or_process_count(ckpt, tmp_path):
    """``eval.sample_forward=true``: bit-identical rows (CSV text) at batch 1, 3, 16 and on 2
    processes. (A batched forward's rounding depends on the batch shape: tested below.)"""
    ref = _eval(ckpt, tmp_path / "b1", 1, "eval.sample_forward=true")
    assert len(ref["ransac"]) > 2 * 3 + 1  # several batches of 3 (and one of 16: the whole split)
    assert ref["ransac"] != ref["no_ransac"]
    for b in (3, 16):
        assert _eval(ckpt, tmp_path / f"b{b}", b, "eval.sample_forward=true") == ref, b
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "ACCELERATE_USE_CPU": "1",
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    out = tmp_path / "two"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_addr",
        "127.0.0.1",
        "--master_port",
        str(_free_port()),
        "-m",
        "geosem",
        "eval",
        "--checkpoint",
        str(ckpt),
        "--split",
        "train",
        "--ransac",
        "both",
        "--out",
        str(out),
        "eval.batch_size=3",
        "eval.sample_forward=true",
    ]
    res = subprocess.run(cmd, env=env, cwd=os.getcwd(), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert _rows(out) == ref
    meta = json.loads((out / "metrics.json").read_text())["meta"]
    assert meta["processes"] == 2 and meta["batch_size"] == 3 and meta["fingerprint"]["digest"]


def test_batched_forward_moves_no_ransac_rows_by_rounding_only(ckpt, tmp_path):
    """The default batched forward: the per-sample draws are the same, so a no-RANSAC row moves
    only by the forward's float rounding between batch sizes (measured on this tiny model: <= 1e-5
    m, 1e-4 deg). RANSAC's ``head_tail`` draw is not continuous in ``P`` (near-tied head entries),
    so its rows are then another draw of the same law (docs/training.md, "Reproducibility contract")."""
    import csv

    def read(out: Path) -> dict[str, list[float]]:
        with open(out / "no_ransac" / "predictions.csv", newline="") as f:
            return {
                r["sample_id"]: [float(r[c]) for c in ("pred_east_m", "pred_north_m", "pred_yaw_deg")]
                for r in csv.DictReader(f)
            }

    _eval(ckpt, tmp_path / "b1", 1)
    _eval(ckpt, tmp_path / "b16", 16)
    one, many = read(tmp_path / "b1"), read(tmp_path / "b16")
    assert sorted(one) == sorted(many)
    for sid, (e, n, yaw) in one.items():
        e2, n2, yaw2 = many[sid]
        assert abs(e - e2) <= 1e-3 and abs(n - n2) <= 1e-3, sid
        assert abs((yaw - yaw2 + 180) % 360 - 180) <= 1e-2, sid
