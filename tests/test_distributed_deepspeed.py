"""DeepSpeed ZeRO-2 under the real trainer, and the engine that runs being the one asked for.

The slow test launches tests/_deepspeed_smoke.py on 2 CPU processes (torchrun, gloo, DeepSpeed's
CPU accelerator) with ``launch/deepspeed_zero2.json``: it trains, stops, resumes in a fresh
pair of processes, continues bit for bit, skips a NaN step (on rank 0 only) through the engine,
clips, communicates gradients in FP32 only, and ``zero_to_fp32.py`` recovers the weights. The
fast tests check the config refusals, the errors where DeepSpeed cannot engage and that
nothing imports deepspeed unless asked for.
"""

import importlib.util
import json
import os
import socket
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from resume_helpers import assert_same_state, final_state
from safetensors.torch import load_file

from geosem.train import build

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DS_JSON = ROOT / "launch" / "deepspeed_zero2.json"
needs_ds = pytest.mark.skipif(importlib.util.find_spec("deepspeed") is None,
                              reason="deepspeed is not installed (make setup installs it)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ds_env() -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ACCELERATE_", "DS_"))}
    return {**env, "OMP_NUM_THREADS": "1", "ACCELERATE_USE_DEEPSPEED": "true",
            "ACCELERATE_DEEPSPEED_CONFIG_FILE": str(DS_JSON)}


def _launch(out: Path, phase: str) -> list[dict]:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_addr", "127.0.0.1", "--master_port", str(_free_port()),
           str(HERE / "_deepspeed_smoke.py"), str(out), phase]
    res = subprocess.run(cmd, env=_ds_env(), capture_output=True, text=True, timeout=420, cwd=out)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-5000:]
    return [json.loads((out / f"{phase}_rank{r}.json").read_text()) for r in range(2)]


@needs_ds
@pytest.mark.slow
def test_zero2_trains_skips_nan_saves_resumes_exactly(tmp_path):
    full = _launch(tmp_path, "full")
    resumed = _launch(tmp_path, "resume")
    a, c = full[0]["A"], resumed[0]["C"]
    # DeepSpeed ZeRO-2 ran, with the engine's own Adam and our schedule, FP32 weights
    for run in (a, full[0]["B"], c, full[1]["A"]):
        assert run["code"] == 0 and run["zero_stage"] == 2 and run["engine"]["engine"] == "deepspeed"
        assert run["optimizer_class"] == "Adam" and run["lr_scheduler"] == "LambdaLR"
        assert run["gradient_clipping"] == 0.5  # train.grad_clip
        assert run["weights_dtype"] == ["torch.float32"]
        assert run["communication_data_type"] == "torch.float32"
        assert run["ipg_bucket_dtypes"] == ["torch.float32"]
    assert "DeepSpeed ZeRO stage 2 on 2 process(es)" in (tmp_path / "A" / "train.log").read_text()
    assert json.loads((tmp_path / "A" / "engine.json").read_text())["zero_stage"] == 2
    # the NaN step (rank 0 only) was skipped by the engine on both ranks: no update, no LR step
    for rank in full:
        tr = rank["A"]["trace"]
        assert [t["bad"] for t in tr] == [[], ["total"], [], [], [], []]
        assert rank["A"]["skipped_steps"] == 1 and rank["A"]["bad_total"] == 1
        assert tr[1]["digest"] == tr[0]["digest"] and tr[2]["digest"] != tr[1]["digest"]
        assert tr[1]["lr"] == tr[0]["lr"] and tr[1]["grad_norm"] == float("inf")
        assert all(0 < t["grad_norm"] < float("inf") for i, t in enumerate(tr) if i != 1)
    # ranks agree (the weights are replicated under ZeRO-2)
    assert [t["digest"] for t in full[0]["A"]["trace"]] == [t["digest"] for t in full[1]["A"]["trace"]]
    # stop at 3 + resume in fresh processes == uninterrupted, bit for bit (weights, LR, grad norms)
    assert [(t["digest"], t["lr"], t["grad_norm"]) for t in c["trace"]] == \
        [(t["digest"], t["lr"], t["grad_norm"]) for t in a["trace"][3:]]
    assert_same_state(tmp_path / "C", final_state(tmp_path / "A", 6), 6)
    # the checkpoint: our weights next to the engine's shards (one optimizer shard per process)
    ck = tmp_path / "C" / "checkpoints" / "step_00000006"
    shards = sorted(p.name for p in (ck / "deepspeed" / "zero").iterdir())
    assert shards == ["mp_rank_00_model_states.pt", "zero_pp_rank_0_mp_rank_00_optim_states.pt",
                      "zero_pp_rank_1_mp_rank_00_optim_states.pt"]
    assert json.loads((ck / "trainer.json").read_text())["engine"] == "deepspeed"
    # gradients went through the reductions in FP32 (at least one gradient's worth per step); no
    # reduced-precision reduction at all (the float64 ones are the logged max-over-ranks timings)
    for phase, ranks, steps in (("full", full, 9), ("resume", resumed, 3)):
        dtypes = ranks[0]["comm_dtypes"]
        assert {k.split(":")[1] for k in dtypes} <= {"torch.float32", "torch.float64"}, (phase, dtypes)
        f32 = sum(v for k, v in dtypes.items() if k.endswith("torch.float32"))
        assert f32 >= steps * a["trainable_numel"], (phase, dtypes)
    # zero_to_fp32 (docs/training.md) recovers the trained weights from the shards
    env = {**_ds_env(), "DS_ACCELERATOR": "cpu"}
    env.pop("ACCELERATE_USE_DEEPSPEED")
    res = subprocess.run([sys.executable, str(ck / "deepspeed" / "zero_to_fp32.py"), str(ck / "deepspeed"),
                          str(tmp_path / "fp32"), "--safe_serialization", "--exclude_frozen_parameters"],
                         env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    got = load_file(str(tmp_path / "fp32" / "model.safetensors"))
    ours = load_file(str(ck / "model.safetensors"))
    assert sorted(got) == sorted(ours) and all(torch.equal(got[k], ours[k]) for k in ours)


# ---- the config: what breaks the FP32 split or the checkpoints is refused, naming the key ----------
def _acc(**over):
    c = json.loads(DS_JSON.read_text())
    c.update(over)
    return SimpleNamespace(state=SimpleNamespace(deepspeed_plugin=SimpleNamespace(deepspeed_config=c))), c


def _cfg():
    from _train_toy import toy_config

    return toy_config("train.grad_clip=0.25", "train.lr=0.003", "train.weight_decay=0.01")


def test_configure_fills_the_shipped_json():
    from geosem.train.batching import resolve_batch
    from geosem.train.zero import configure

    acc, c = _acc()
    configure(acc, _cfg(), resolve_batch(24, 0, 4))
    assert c["gradient_clipping"] == 0.25 and c["communication_data_type"] == "fp32"
    sizes = (c["train_micro_batch_size_per_gpu"], c["gradient_accumulation_steps"], c["train_batch_size"])
    assert sizes == (6, 1, 24)
    assert c["optimizer"]["type"] == "Adam" and c["optimizer"]["params"]["lr"] == 0.003
    assert c["optimizer"]["params"]["adam_w_mode"] is False and c["optimizer"]["params"]["torch_adam"] is True
    assert c["optimizer"]["params"]["weight_decay"] == 0.01
    assert c["zero_optimization"]["stage"] == 2 and not c["torch_autocast"]["enabled"]


@pytest.mark.parametrize("over,match", [
    ({"torch_autocast": {"enabled": True, "dtype": "bfloat16"}}, "torch_autocast.enabled=true"),
    ({"bf16": {"enabled": True}}, "bf16.enabled"),
    ({"fp16": {"enabled": "auto"}}, "fp16.enabled"),
    ({"communication_data_type": "bf16"}, "communication_data_type=bf16"),
    ({"zero_optimization": {"stage": 3}}, "stage=3"),
    ({"zero_optimization": {"stage": 0}}, "stage=0"),
    ({"optimizer": {"type": "AdamW"}}, "'optimizer' section"),
    ({"scheduler": {"type": "WarmupLR"}}, "'scheduler' section"),
])
def test_configure_refuses(over, match):
    from geosem.train.batching import resolve_batch
    from geosem.train.zero import configure

    acc, _ = _acc(**over)
    with pytest.raises(build.EngineError, match=match):
        configure(acc, _cfg(), resolve_batch(4, 0, 2))


# ---- DeepSpeed asked for where it cannot engage: an error naming why, never plain DDP ---------------
def _dev(kind="cpu"):
    return SimpleNamespace(type=kind, device=torch.device(kind), requested=kind, index=None)


@needs_ds
def test_deepspeed_without_a_launcher_is_an_error(monkeypatch):
    monkeypatch.setenv("ACCELERATE_USE_DEEPSPEED", "true")
    monkeypatch.delenv("LOCAL_RANK", raising=False)
    with pytest.raises(build.EngineError, match="LOCAL_RANK is unset"):
        build.check_deepspeed(_dev())


@needs_ds
def test_deepspeed_accelerator_mismatch_is_an_error(monkeypatch):
    monkeypatch.setenv("LOCAL_RANK", "0")
    monkeypatch.setenv("DS_ACCELERATOR", "cuda")
    with pytest.raises(build.EngineError, match="DS_ACCELERATOR=cuda"):
        build.check_deepspeed(_dev())


def test_deepspeed_not_installed_or_wrong_version_is_an_error(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "deepspeed" else real(n, *a))
    with pytest.raises(build.EngineError, match="deepspeed is not installed"):
        build.check_deepspeed(_dev())
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda n, *a: object() if n == "deepspeed" else real(n, *a))
    monkeypatch.setattr("importlib.metadata.version", lambda n: "0.15.4")
    with pytest.raises(build.EngineError, match="deepspeed 0.15.4 is installed"):
        build.check_deepspeed(_dev())
    assert build._version_in("0.20.3", build.DEEPSPEED_MIN, build.DEEPSPEED_BELOW)
    assert not build._version_in("0.21.0", build.DEEPSPEED_MIN, build.DEEPSPEED_BELOW)


def test_other_commands_refuse_deepspeed(monkeypatch):
    monkeypatch.setenv("ACCELERATE_USE_DEEPSPEED", "true")
    with pytest.raises(build.EngineError, match="only `geosem train` runs under"):
        build.make_accelerator(_dev())


def test_engine_description_single_and_ddp():
    one = SimpleNamespace(num_processes=1, distributed_type="DistributedType.NO", device=torch.device("cpu"),
                          state=SimpleNamespace(backend=None))
    assert build.engine_description(one)["engine"] == "single"
    two = SimpleNamespace(num_processes=2, distributed_type="DistributedType.MULTI_CPU",
                          device=torch.device("cpu"), state=SimpleNamespace(backend="gloo"))
    d = build.engine_description(two)
    assert d["engine"] == "ddp" and d["processes"] == 2 and "DistributedDataParallel on 2" in d["text"]


# ---- deepspeed is imported only when asked for (issue 26) ---------------------------------------------
def test_training_without_deepspeed_never_imports_it(tmp_path):
    code = f"""
import sys
sys.path.insert(0, {str(HERE)!r})
from _train_toy import make_trainer
from geosem.train.fit import fit
import geosem.train.loop, geosem.train.build, geosem.train.evaluate, geosem.cli
tr = make_trainer({str(tmp_path / 'run')!r}, "train.max_steps=2", "train.val_every=2")
assert fit(tr) == 0 and tr.engine["engine"] == "single", tr.engine
bad = sorted(m for m in sys.modules if m == "deepspeed" or m.startswith("deepspeed."))
print("DEEPSPEED_MODULES", bad)
"""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ACCELERATE_", "DS_"))}
    res = subprocess.run([sys.executable, "-c", code], env={**env, "OMP_NUM_THREADS": "1"},
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    assert "DEEPSPEED_MODULES []" in res.stdout, res.stdout[-2000:]
    assert "Setting accelerator to CPU" not in res.stdout + res.stderr
    assert json.loads((tmp_path / "run" / "engine.json").read_text())["engine"] == "single"
