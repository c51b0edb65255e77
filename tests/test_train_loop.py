"""Training loop: determinism, exact resume (also after SIGTERM), bad-step skipping, config checks."""

import os
import signal

import pytest
import torch
from _train_toy import make_trainer, params, toy_config

from geosem.train.checkpoint import latest_checkpoint
from geosem.train.fit import fit
from geosem.train.loop import BadStepLimit
from geosem.train.state import check_resume_config, config_yaml
from geosem.train.toy import ToyModel

# 96 toy samples / 40 = 2 steps per epoch: the runs cross epoch boundaries, resume mid-epoch
STEPS = ["train.global_batch=40", "train.max_steps=6", "train.val_every=-1", "train.ckpt_every=0",
         "run.deterministic=true", "train.lr=0.01"]


def _run(tmp, *extra, **kw):
    tr = make_trainer(tmp, *STEPS, *extra, **kw)
    code = fit(tr)
    return tr, code


def test_same_seed_same_losses(tmp_path):
    a, _ = _run(tmp_path / "a", "train.max_steps=3")
    b, _ = _run(tmp_path / "b", "train.max_steps=3")
    assert len(a.loss_history) == 3 and a.loss_history == b.loss_history
    c, _ = _run(tmp_path / "c", "train.max_steps=3", "run.seed=1")
    assert c.loss_history != a.loss_history


def test_resume_equals_uninterrupted(tmp_path):
    full, _ = _run(tmp_path / "full")
    half, code = _run(tmp_path / "part", stop_at_step=3)
    assert code == 0 and half.state.global_step == 3
    ckpt = latest_checkpoint(tmp_path / "part")
    rest, _ = _run(tmp_path / "part", resume=ckpt)
    assert half.loss_history + rest.loss_history == full.loss_history
    for k, v in params(full).items():
        assert torch.equal(v, params(rest)[k]), k


class SignalAt(ToyModel):
    """Sends ``signum`` (SIGTERM) to this process during the loss of call ``at``."""

    def __init__(self, at, signum=signal.SIGTERM):
        super().__init__()
        self.calls, self.at, self.signum = 0, at, signum

    def loss(self, pred, batch):
        self.calls += 1
        if self.calls == self.at:
            os.kill(os.getpid(), self.signum)
        return super().loss(pred, batch)


def test_sigterm_saves_and_resume_is_exact(tmp_path):
    full, _ = _run(tmp_path / "full")
    torch.manual_seed(0)
    tr, code = _run(tmp_path / "sig", model=SignalAt(2))
    assert code == 143 and tr.state.global_step == 2  # the step in flight finishes, then it stops
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    rest, _ = _run(tmp_path / "sig", resume=latest_checkpoint(tmp_path / "sig"))
    assert rest.state.global_step == 6
    for k, v in params(full).items():
        assert torch.equal(v, params(rest)[k]), k


@pytest.mark.skipif(not hasattr(signal, "SIGHUP"), reason="no SIGHUP on this platform")
def test_sighup_saves_like_sigterm(tmp_path):
    """Closing the terminal (SIGHUP) saves a checkpoint and stops, as SIGTERM does (exit 129)."""
    torch.manual_seed(0)
    before = signal.getsignal(signal.SIGHUP)  # SIG_IGN under nohup: restored to what it was
    tr, code = _run(tmp_path / "hup", model=SignalAt(2, signal.SIGHUP))
    assert code == 129 and tr.state.global_step == 2
    assert signal.getsignal(signal.SIGHUP) is before
    assert latest_checkpoint(tmp_path / "hup").name == "step_00000002"


class NaNAt(ToyModel):
    def __init__(self, calls):
        super().__init__()
        self.n, self.bad = 0, calls

    def loss(self, pred, batch):
        out = super().loss(pred, batch)
        self.n += 1
        if self.bad == "all" or self.n in self.bad:
            out["yaw"] = out["yaw"] * float("nan")
            out["total"] = out["pos"] + out["yaw"]
        return out


def test_nan_step_is_skipped_and_named(tmp_path, caplog):
    import logging

    logging.getLogger("geosem.train").propagate = True
    tr = make_trainer(tmp_path, *STEPS, model=NaNAt({3}))
    logging.getLogger("geosem.train").propagate = True
    with caplog.at_level(logging.WARNING, logger="geosem.train"):
        fit(tr)
    assert tr.state.bad_total == 1 and tr.state.global_step == 6
    assert any("step 3 skipped: non-finite total, yaw" in r.getMessage() for r in caplog.records)
    adam_steps = {int(s["step"]) for s in tr.optimizer.optimizer.state.values()}
    assert adam_steps == {5}  # 6 steps, one without an update
    assert all(torch.isfinite(v).all() for v in params(tr).values())


def test_consecutive_bad_steps_stop_the_run(tmp_path):
    tr = make_trainer(tmp_path, *STEPS, "train.max_bad_steps=3", model=NaNAt("all"))
    with pytest.raises(BadStepLimit, match=r"3 consecutive steps .*max_bad_steps=3.*yaw"):
        fit(tr)


def test_resume_with_other_config_is_refused(tmp_path):
    saved = config_yaml(toy_config("train.lr=0.001"))
    with pytest.raises(ValueError, match=r"(?s)refusing to resume.*train.lr: 0.001 -> 0.0001"):
        check_resume_config(saved, toy_config(), tmp_path)
    check_resume_config(saved, toy_config("train.lr=0.001", "train.log_every=7"), tmp_path)


def test_world_size_that_cannot_split_is_refused_before_any_write(tmp_path, monkeypatch, capsys):
    """WORLD_SIZE=5 at global batch 4: refused before the lock, the process group and any file."""
    from _train_toy import TOY

    from geosem.cli import main

    monkeypatch.setenv("WORLD_SIZE", "5")
    monkeypatch.setenv("RANK", "0")
    run = tmp_path / "run"
    assert main(["train", "--config", "tiny", "--run-dir", str(run), *TOY]) == 2
    err = capsys.readouterr().err
    assert "train.global_batch=4 cannot be split over 5 processes" in err and "at most 4 processes" in err
    assert not run.exists()


def test_per_device_batch_is_a_cap(tmp_path):
    assert make_trainer(tmp_path, "train.per_device_batch=3").plan.accumulation == 2  # 2 x 2 <= 3


def test_accumulation_matches_one_big_batch(tmp_path):
    a, _ = _run(tmp_path / "a", "train.per_device_batch=40")
    b, _ = _run(tmp_path / "b", "train.per_device_batch=10")
    assert b.plan.accumulation == 4
    for k, v in params(a).items():
        assert torch.allclose(v, params(b)[k], atol=1e-5), k


def test_resume_accepts_keys_added_since_with_the_older_behaviour(tmp_path):
    """A checkpoint written before train.protocol / train.onecycle_* existed resumes under the shared
    protocol (what the older code ran); asking it for DenseFlow's protocol is refused."""
    from omegaconf import OmegaConf

    old = OmegaConf.create(config_yaml(toy_config()))
    for k in ("protocol", "onecycle_pct", "onecycle_steps"):
        del old.train[k]
    del old.eval["sample_forward"]  # added with per-sample evaluation (batched: the older code)
    del old.run["dist_timeout_s"]  # a timeout for hung peers: may change on any resume
    saved = OmegaConf.to_yaml(old)
    check_resume_config(saved, toy_config(), tmp_path)
    check_resume_config(saved, toy_config("run.dist_timeout_s=60"), tmp_path)
    with pytest.raises(ValueError, match=r"train.protocol: '<absent>' -> 'denseflow'"):
        check_resume_config(saved, toy_config("train.protocol=denseflow"), tmp_path)
    with pytest.raises(ValueError, match=r"eval.sample_forward: '<absent>' -> True"):
        check_resume_config(saved, toy_config("eval.sample_forward=true"), tmp_path)


def test_resume_ignores_the_settings_of_another_back_end(tmp_path):
    """An FG^2 checkpoint resumes when a default of model.denseflow / model.viewbridge changed
    since; the same change refuses a DenseFlow run's resume."""
    saved = config_yaml(
        toy_config("model.denseflow.camera_height_m=1.65", "model.viewbridge.surface_samples=3")
    )
    check_resume_config(saved, toy_config(), tmp_path)
    df = config_yaml(toy_config("model.backend=denseflow", "model.denseflow.camera_height_m=1.65"))
    with pytest.raises(ValueError, match=r"model.denseflow.camera_height_m: 1.65 -> "):
        check_resume_config(df, toy_config("model.backend=denseflow"), tmp_path)
