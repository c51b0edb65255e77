"""What a cluster user reads: every train.log line tagged with the date and [rank/host]; grad norm,
ETA, elapsed, max-over-ranks times, TFLOPS, memory in train.log and TensorBoard; samples/s without
validation and checkpoint time; summary.json at every exit (finished, signal, error)."""

import glob
import json
import re
import signal
import time

import pytest
import torch
from _train_toy import make_trainer

from geosem.train import perf
from geosem.train.fit import fit
from geosem.train.loop import BadStepLimit
from geosem.train.toy import ToyModel

LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d \[0/[^\]]+\] (INFO|WARNING|ERROR) ")


def _run(tmp_path, *extra, model=None):
    tr = make_trainer(tmp_path, "train.max_steps=4", "train.log_every=2", "train.val_every=-1", *extra,
                      model=model)
    code = fit(tr)
    return tr, code, (tmp_path / "train.log").read_text()


def test_log_lines_carry_date_rank_host_grad_norm_eta(tmp_path):
    tr, code, log = _run(tmp_path, "train.grad_clip=0.5")
    assert code == 0
    lines = log.splitlines()
    assert lines and all(LINE.match(ln) for ln in lines), [ln for ln in lines if not LINE.match(ln)][:3]
    step = next(ln for ln in lines if " step 4/4 " in ln)
    for part in ("grad_norm=", "samples/s=", "(max over ranks: data=", "tflops/device=", "mem reserved=",
                 "elapsed=0:00:", "eta=0:00:00"):
        assert part in step, (part, step)
    assert "MFU not reported: no peak FLOPS known for device 'cpu'" in log  # said once
    assert log.count("MFU not reported") == 1
    assert (tmp_path / "logs" / "train_rank0.log").read_text() == log  # the per-rank copy
    assert tr.flops_per_sample and tr.flops_per_sample > 0


def test_grad_norm_is_the_clip_norm(tmp_path):
    """With the clip off, the logged norm is the unclipped global norm (the weights move the same)."""
    tr = make_trainer(tmp_path, "train.max_steps=1", "train.log_every=1", "train.val_every=-1")
    fit(tr)
    g = float(tr.last_grad_norm)
    tr2 = make_trainer(tmp_path / "b", "train.max_steps=1", "train.log_every=1", "train.val_every=-1",
                       "train.grad_clip=1e9")
    fit(tr2)
    assert g > 0 and abs(float(tr2.last_grad_norm) - g) <= 1e-5 * g


def test_tensorboard_has_the_cluster_scalars(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    _run(tmp_path)
    ea = EventAccumulator(glob.glob(str(tmp_path / "tb" / "*"))[0])
    ea.Reload()
    want = {"train/grad_norm", "perf/eta_s", "perf/elapsed_s", "perf/step_data_s_max_rank",
            "perf/step_compute_s_max_rank", "perf/tflops_per_device", "perf/mem_reserved_mib",
            "perf/mem_reserved_pct", "perf/mem_peak_mib", "perf/excluded_s"}
    assert want <= set(ea.Tags()["scalars"]), want - set(ea.Tags()["scalars"])


def test_mfu_from_a_known_peak(tmp_path, monkeypatch):
    monkeypatch.setenv("GEOSEM_PEAK_TFLOPS", "1e-3")
    tr, _, log = _run(tmp_path)
    assert "MFU against 0.001 TFLOPS per device (GEOSEM_PEAK_TFLOPS)" in log and " mfu=" in log
    assert perf.peak_tflops(torch.device("cpu"), True)[0] == 1e-3
    monkeypatch.delenv("GEOSEM_PEAK_TFLOPS")
    assert perf.peak_tflops(torch.device("cpu"), True)[0] is None


def test_peak_table_prefers_the_longer_name(monkeypatch):
    monkeypatch.delenv("GEOSEM_PEAK_TFLOPS", raising=False)
    monkeypatch.setattr(perf, "device_name", lambda d: "NVIDIA H100 PCIe")
    assert perf.peak_tflops(torch.device("cuda"), True)[0] == 756.0
    monkeypatch.setattr(perf, "device_name", lambda d: "NVIDIA H100 80GB HBM3")
    assert perf.peak_tflops(torch.device("cuda"), False)[0] == 67.0


def test_samples_per_s_leaves_out_checkpoint_time(tmp_path, monkeypatch):
    from geosem.train.loop import Trainer

    save = Trainer.save

    def slow_save(self):
        time.sleep(0.5)
        return save(self)

    monkeypatch.setattr(Trainer, "save", slow_save)
    tr, _, _ = _run(tmp_path, "train.ckpt_every=1", "train.log_every=4")
    summary = json.loads((tmp_path / "summary.json").read_text())
    last = summary["final_metrics"]
    # 3 saves of 0.5 s fall inside the 4-step interval; none of it counts as training time
    assert last["perf/excluded_s"] >= 1.5 and last["perf/step_s"] * 4 < summary["wall_s"] - 1.5


def test_summary_json_when_finished(tmp_path):
    _run(tmp_path, "train.val_every=2")
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["exit_reason"] == "finished" and s["exit_code"] == 0 and s["steps"] == 4
    assert s["samples_per_s"] > 0 and s["peak_memory_mib"] > 0 and s["wall_s"] > 0
    assert s["best_checkpoint"].endswith("checkpoints/best") and s["best_step"] in (2, 4)
    assert "train/loss/total" in s["final_metrics"] and "loc_mean_m" in s["final_validation"]


def test_summary_json_at_stop_at_step(tmp_path):
    tr = make_trainer(tmp_path, "train.max_steps=4", "train.val_every=-1", stop_at_step=2)
    assert fit(tr) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["exit_reason"] == "stop_at_step" and s["steps"] == 2
    assert s["last_checkpoint"].endswith("00000002")


def test_summary_json_after_an_error(tmp_path):
    class AlwaysNaN(ToyModel):
        def loss(self, pred, batch):
            return {k: v * float("nan") for k, v in super().loss(pred, batch).items()}

    tr = make_trainer(tmp_path, "train.max_steps=4", "train.max_bad_steps=2", model=AlwaysNaN())
    with pytest.raises(BadStepLimit):
        fit(tr)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["exit_reason"].startswith("error BadStepLimit: stopping: 2 consecutive") and s["exit_code"] == 1
    assert s["steps"] == 2 and s["bad_steps_total"] == 2


def test_summary_json_after_a_signal(tmp_path):
    class Signals(ToyModel):
        def loss(self, pred, batch):
            signal.raise_signal(signal.SIGTERM)
            return super().loss(pred, batch)

    tr = make_trainer(tmp_path, "train.max_steps=4", model=Signals())
    assert fit(tr) == 143
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["exit_reason"] == "signal SIGTERM" and s["exit_code"] == 143 and s["steps"] == 1

