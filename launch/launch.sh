#!/usr/bin/env bash
# Launch `geosem train` on a chosen topology. Usage:
#   launch/launch.sh TOPOLOGY CONFIG [geosem train arguments / key=value overrides ...]
# TOPOLOGY: cpu1 | cpu2 | cpu2-torchrun | npu8 | npu-nodes | cuda | deepspeed
# Environment: NPROC (processes per node, cuda/deepspeed default: all GPUs), MASTER_ADDR,
# MASTER_PORT (29500), NNODES, MACHINE_RANK (npu-nodes). See docs/training.md, "Launching".
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
topology="${1:?usage: launch/launch.sh TOPOLOGY CONFIG [args...]}"
config="${2:?usage: launch/launch.sh TOPOLOGY CONFIG [args...]}"
shift 2
bin="${GEOSEM_BIN:-$(dirname "$here")/.venv/bin}"
accel="$bin/accelerate"
port="${MASTER_PORT:-29500}"
train=(-m geosem train --config "$config" "$@")

case "$topology" in
  cpu1)
    exec "$bin/python" "${train[@]}" run.device=cpu ;;
  cpu2)  # --cpu --num_processes 2 would start ONE process: use --multi_gpu with ACCELERATE_USE_CPU
    ACCELERATE_USE_CPU=1 exec "$accel" launch --config_file "$here/accelerate_cpu_2.yaml" --multi_gpu \
      --num_processes "${NPROC:-2}" --main_process_port "$port" "${train[@]}" run.device=cpu ;;
  cpu2-torchrun)
    ACCELERATE_USE_CPU=1 exec "$bin/torchrun" --nproc_per_node "${NPROC:-2}" --master_port "$port" \
      "${train[@]}" run.device=cpu ;;
  npu8)
    export HCCL_CONNECT_TIMEOUT="${HCCL_CONNECT_TIMEOUT:-1200}" HCCL_EXEC_TIMEOUT="${HCCL_EXEC_TIMEOUT:-1800}"
    exec "$accel" launch --config_file "$here/accelerate_npu_8.yaml" --num_processes "${NPROC:-8}" \
      --main_process_port "$port" "${train[@]}" run.device=npu ;;
  npu-nodes)
    export HCCL_CONNECT_TIMEOUT="${HCCL_CONNECT_TIMEOUT:-1200}" HCCL_EXEC_TIMEOUT="${HCCL_EXEC_TIMEOUT:-1800}"
    nnodes="${NNODES:-2}"; per="${NPROC:-8}"
    exec "$accel" launch --config_file "$here/accelerate_npu_multinode.yaml" --num_machines "$nnodes" \
      --num_processes "$((nnodes * per))" --machine_rank "${MACHINE_RANK:?set MACHINE_RANK}" \
      --main_process_ip "${MASTER_ADDR:?set MASTER_ADDR}" --main_process_port "$port" \
      "${train[@]}" run.device=npu ;;
  cuda)
    n="${NPROC:-$(nvidia-smi -L | wc -l)}"
    exec "$accel" launch --config_file "$here/accelerate_cuda.yaml" --num_processes "$n" \
      --main_process_port "$port" "${train[@]}" run.device=cuda ;;
  deepspeed)
    n="${NPROC:-$(nvidia-smi -L 2>/dev/null | wc -l)}"
    exec "$accel" launch --config_file "$here/accelerate_deepspeed_zero2.yaml" --num_processes "$n" \
      --main_process_port "$port" "${train[@]}" ;;
  *)
    echo "unknown topology '$topology'; known: cpu1 cpu2 cpu2-torchrun npu8 npu-nodes cuda deepspeed" >&2
    exit 2 ;;
esac
