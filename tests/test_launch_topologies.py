"""launch/launch.sh --dry-run per topology, in a faked environment (no NPU, GPU or scheduler needed):
the exact command it would run, the node mapping of SLURM / Volcano / torchrun-style variables,
c10d restarts with --resume auto, and its pre-flight refusals (CANN not sourced, several network
interfaces without *_SOCKET_IFNAME, one SLURM task per process). One real cpu2-torchrun launch
checks the per-rank logs it asks for."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / "launch" / "launch.sh"
BIN = str(Path(sys.executable).parent)
CANN = {"ASCEND_TOOLKIT_HOME": "/usr/local/Ascend/ascend-toolkit/latest"}
SCHEDULER = ("SLURM_", "PET_", "NNODES", "NODE_RANK", "MACHINE_RANK", "MASTER_ADDR", "MASTER_PORT",
             "WORLD_SIZE", "RANK", "NPROC", "MAX_RESTARTS", "RDZV_BACKEND", "ASCEND_", "HCCL_", "NCCL_",
             "GLOO_", "PYTORCH_NPU")


def _launch(*args: str, cwd: Path, path: str = "/usr/bin:/bin", **env: str
            ) -> subprocess.CompletedProcess:
    full = {k: v for k, v in os.environ.items() if not k.startswith(SCHEDULER)}
    full.update({"PATH": path, "PYTHONPATH": str(ROOT), "GEOSEM_BIN": BIN, "GEOSEM_NET_IFACES": "eth0",
                 **env})
    return subprocess.run(["bash", str(LAUNCH), *args], capture_output=True, text=True, env=full, cwd=cwd,
                          timeout=120)


def _dry(topology: str, tmp_path: Path, *args: str, **env: str) -> list[str]:
    res = _launch("--dry-run", topology, "tiny", "--run-dir", "run", *args, cwd=tmp_path, **env)
    assert res.returncode == 0, res.stderr
    assert not (tmp_path / "run").exists()  # a dry run writes nothing
    return shlex.split(res.stdout)


def _opt(cmd: list[str], name: str) -> str:
    return cmd[cmd.index(name) + 1]


def test_npu8(tmp_path):
    cmd = _dry("npu8", tmp_path, **CANN)
    assert cmd[0] == "env" and "PYTORCH_NPU_ALLOC_CONF=expandable_segments:True" in cmd
    assert cmd[cmd.index("launch") - 1] == f"{BIN}/accelerate"
    assert _opt(cmd, "--config_file") == str(ROOT / "launch" / "accelerate_npu_8.yaml")
    assert _opt(cmd, "--num_processes") == "8" and _opt(cmd, "--tee") == "3"
    assert _opt(cmd, "--log_dir") == str(tmp_path / "run" / "logs")  # absolute: <run dir>/logs
    assert cmd[-1] == "run.device=npu" and cmd[cmd.index("-m"):cmd.index("-m") + 5] == [
        "-m", "geosem", "train", "--config", "tiny"]
    assert "--max_restarts" not in cmd and "--resume" not in cmd


def test_npu_nodes_2x8_by_hand(tmp_path):
    cmd = _dry("npu-nodes", tmp_path, NNODES="2", NODE_RANK="1", MASTER_ADDR="10.0.0.1", **CANN)
    assert _opt(cmd, "--num_machines") == "2" and _opt(cmd, "--num_processes") == "16"
    assert _opt(cmd, "--machine_rank") == "1" and _opt(cmd, "--main_process_ip") == "10.0.0.1"
    assert _opt(cmd, "--rdzv_backend") == "c10d" and _opt(cmd, "--main_process_port") == "29500"
    assert _opt(cmd, "--config_file").endswith("accelerate_npu_multinode.yaml")


def test_user_settings_win(tmp_path):
    cmd = _dry("npu-nodes", tmp_path, NNODES="2", NODE_RANK="0", MASTER_ADDR="n0", RDZV_BACKEND="static",
               PYTORCH_NPU_ALLOC_CONF="max_split_size_mb:128", MASTER_PORT="29612", NPROC="4", **CANN)
    assert _opt(cmd, "--rdzv_backend") == "static" and "PYTORCH_NPU_ALLOC_CONF=max_split_size_mb:128" in cmd
    assert _opt(cmd, "--main_process_port") == "29612" and _opt(cmd, "--num_processes") == "8"


def test_npu_nodes_restarts_resume_auto(tmp_path):
    cmd = _dry("npu-nodes", tmp_path, NNODES="2", NODE_RANK="0", MASTER_ADDR="n0", MAX_RESTARTS="3", **CANN)
    assert _opt(cmd, "--max_restarts") == "3" and _opt(cmd, "--resume") == "auto"
    kept = _dry("npu-nodes", tmp_path, "--resume", "runs/x/checkpoints/step_00000004", NNODES="2",
                NODE_RANK="0", MASTER_ADDR="n0", MAX_RESTARTS="3", **CANN)
    assert kept.count("--resume") == 1 and _opt(kept, "--resume").endswith("step_00000004")


def test_slurm_maps_nodes_and_master_without_scontrol(tmp_path):
    cmd = _dry("npu-nodes", tmp_path, SLURM_JOB_ID="77", SLURM_NNODES="2", SLURM_NODEID="1",
               SLURM_JOB_NODELIST="npu[07-08,11]", SLURM_NTASKS_PER_NODE="1", **CANN)
    assert _opt(cmd, "--num_machines") == "2" and _opt(cmd, "--machine_rank") == "1"
    assert _opt(cmd, "--main_process_ip") == "npu07"


def test_slurm_master_from_scontrol(tmp_path):
    fake = tmp_path / "bin"
    fake.mkdir()
    script = '#!/bin/sh\n[ "$1 $2" = "show hostnames" ] && printf "head-a\\nhead-b\\n"\n'
    (fake / "scontrol").write_text(script)
    (fake / "scontrol").chmod(0o755)
    cmd = _dry("npu-nodes", tmp_path, path=f"{fake}:/usr/bin:/bin", SLURM_NNODES="2", SLURM_NODEID="0",
               SLURM_JOB_NODELIST="head-[a-b]", **CANN)
    assert _opt(cmd, "--main_process_ip") == "head-a" and _opt(cmd, "--machine_rank") == "0"


def test_volcano_pods_are_nodes_and_their_ranks_do_not_leak(tmp_path):
    cmd = _dry("npu-nodes", tmp_path, WORLD_SIZE="4", RANK="3", MASTER_ADDR="job-master-0", **CANN)
    assert _opt(cmd, "--num_machines") == "4" and _opt(cmd, "--num_processes") == "32"
    assert _opt(cmd, "--machine_rank") == "3" and _opt(cmd, "--main_process_ip") == "job-master-0"
    assert cmd[:5] == ["env", "-u", "WORLD_SIZE", "-u", "RANK"]
    pet = _dry("npu-nodes", tmp_path, PET_NNODES="2", PET_NODE_RANK="1", MASTER_ADDR="m", **CANN)
    assert _opt(pet, "--num_machines") == "2" and _opt(pet, "--machine_rank") == "1"


def test_deepspeed_gets_an_absolute_json(tmp_path):
    cmd = _dry("deepspeed", tmp_path, NPROC="4")
    ds = _opt(cmd, "--deepspeed_config_file")
    assert Path(ds).is_absolute() and Path(ds).is_file() and json.loads(Path(ds).read_text())
    assert _opt(cmd, "--config_file").endswith("accelerate_deepspeed_zero2.yaml")
    assert _opt(cmd, "--num_processes") == "4"


def test_cuda(tmp_path):
    cmd = _dry("cuda", tmp_path, NPROC="2", SLURM_GPUS_ON_NODE="8")  # NPROC wins
    assert _opt(cmd, "--num_processes") == "2" and cmd[-1] == "run.device=cuda"
    assert _opt(_dry("cuda", tmp_path, SLURM_GPUS_ON_NODE="8"), "--num_processes") == "8"


def test_cpu2_and_torchrun(tmp_path):
    cmd = _dry("cpu2", tmp_path)
    assert "ACCELERATE_USE_CPU=1" in cmd and "--multi_gpu" in cmd and _opt(cmd, "--num_processes") == "2"
    tr = _dry("cpu2-torchrun", tmp_path, MAX_RESTARTS="1")
    assert tr[tr.index("--nproc_per_node") - 1] == f"{BIN}/torchrun"
    assert _opt(tr, "--log-dir") == str(tmp_path / "run" / "logs") and _opt(tr, "--max_restarts") == "1"


def test_run_dir_of_the_config_when_not_given(tmp_path):
    res = _launch("--dry-run", "cpu2", "tiny", "run.name=abc", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert _opt(shlex.split(res.stdout), "--log_dir") == str(tmp_path / "runs" / "abc" / "logs")


@pytest.mark.parametrize(("topology", "env", "message"), [
    ("npu8", {}, "source its set_env.sh"),
    ("npu-nodes", {"NNODES": "2", "NODE_RANK": "0", "MASTER_ADDR": "m", "GEOSEM_NET_IFACES": "eth0 ib0",
                   **CANN},
     "several network interfaces (eth0 ib0) and HCCL_SOCKET_IFNAME is not set"),
    ("npu-nodes", {"SLURM_NNODES": "2", "SLURM_NODEID": "0", "SLURM_JOB_NODELIST": "a,b",
                   "SLURM_NTASKS_PER_NODE": "8", **CANN}, "run one task per node"),
    ("npu-nodes", {"NNODES": "2", "MASTER_ADDR": "m", **CANN}, "no node rank"),
    ("npu-nodes", {"NNODES": "2", "NODE_RANK": "2", "MASTER_ADDR": "m", **CANN}, "must be in 0..1"),
    ("cpu2", {"SLURM_NNODES": "2", "SLURM_NODEID": "0", "SLURM_JOB_NODELIST": "a,b"}, "runs on one node"),
    ("cpu2-torchrun", {"MAX_RESTARTS": "x"}, "MAX_RESTARTS=x is not a count"),
])
def test_preflight_refusals(tmp_path, topology, env, message):
    res = _launch("--dry-run", topology, "tiny", "--run-dir", "run", cwd=tmp_path, **env)
    assert res.returncode == 2 and message in res.stderr, res.stderr


def test_multi_nic_passes_with_the_ifname(tmp_path):
    cmd = _dry("npu-nodes", tmp_path, NNODES="2", NODE_RANK="0", MASTER_ADDR="m",
               GEOSEM_NET_IFACES="eth0 ib0", HCCL_SOCKET_IFNAME="ib0", **CANN)
    assert _opt(cmd, "--num_machines") == "2"


@pytest.mark.slow
def test_cpu2_torchrun_writes_per_rank_logs(tmp_path):
    """A real two-process launch: torchrun's tee'd stdout/stderr of each rank under <run>/logs, the
    trainer's own per-rank logs with a [rank/host] tag and a date, and summary.json."""
    toy = ["data.dataset=toy", "model.backend=toy", "train.max_steps=2", "train.global_batch=6",
           "train.val_every=-1", "train.image_every=0", "train.log_every=1", "train.progress=false"]
    res = _launch("cpu2-torchrun", "tiny", "--run-dir", "run", *toy, cwd=tmp_path, OMP_NUM_THREADS="1",
                  MASTER_PORT=str(_free_port()))
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    logs = tmp_path / "run" / "logs"
    tee = sorted(p.relative_to(logs).parts[-2:] for p in logs.rglob("std*.log"))
    assert ("0", "stderr.log") in tee and ("1", "stderr.log") in tee
    rank1 = (logs / "train_rank1.log").read_text()
    assert " [1/" in rank1 and "step 2/2" in rank1
    line = (tmp_path / "run" / "train.log").read_text().splitlines()[0]
    assert line[:4].isdigit() and line[4] == "-" and " [0/" in line  # 2026-01-02 03:04:05 [0/host] ...
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["exit_reason"] == "finished"


def _free_port() -> int:
    from dist_helpers import free_port

    return free_port()
