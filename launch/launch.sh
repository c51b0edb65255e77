#!/usr/bin/env bash
# Launch `geosem train` on a chosen topology. Usage:
#   launch/launch.sh [--dry-run] TOPOLOGY CONFIG [geosem train arguments / key=value overrides ...]
# TOPOLOGY: cpu1 | cpu2 | cpu2-torchrun | npu8 | npu-nodes | cuda | deepspeed
# CONFIG: a shipped config name (vigor_cross_unknown_gs_fg2) or a YAML file.
# --dry-run: print the exact command (environment included) and exit without running it.
# It runs the python / accelerate / torchrun of the ACTIVE environment (the first on PATH: activate
# the virtualenv or conda env where geosem is installed); GEOSEM_BIN=/path/to/env/bin overrides.
#
# Environment:
#   NPROC          processes per node (cuda/deepspeed default: the GPUs nvidia-smi lists;
#                  npu8/npu-nodes: 8; cpu2: 2)
#   MASTER_PORT    rendezvous port (29500)
#   MAX_RESTARTS   > 0: restart a failed worker group that many times (c10d rendezvous); every
#                  attempt runs with --resume auto, so a restart continues the last checkpoint
#   RDZV_BACKEND   multi-node rendezvous: c10d (default) or static
# Nodes (npu-nodes), first match wins:
#   NNODES / NODE_RANK (or MACHINE_RANK) / MASTER_ADDR   set by hand
#   SLURM: SLURM_NNODES, SLURM_NODEID; MASTER_ADDR from `scontrol show hostnames
#          $SLURM_JOB_NODELIST` (else the list's first name); one task per node
#          (srun --ntasks-per-node=1 launch/launch.sh ...)
#   torchrun-style (Kubeflow PyTorchJob): PET_NNODES, PET_NODE_RANK, MASTER_ADDR
#   Volcano / Kubeflow pods: WORLD_SIZE = pods (nodes), RANK = this pod, MASTER_ADDR
# NPU topologies need CANN's set_env.sh sourced (ASCEND_TOOLKIT_HOME / ASCEND_HOME_PATH) and get
# PYTORCH_NPU_ALLOC_CONF=expandable_segments:True unless set; a multi-node (npu-nodes) run on a
# host with several network interfaces needs HCCL_SOCKET_IFNAME.
# Every rank's stdout / stderr is also written under <run dir>/logs (--tee 3 --log_dir).
# See docs/training.md, "Launching".
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
usage="usage: launch/launch.sh [--dry-run] TOPOLOGY CONFIG [args...]"
dry_run=0
while [[ "${1:-}" == --* ]]; do
  case "$1" in
    --dry-run) dry_run=1; shift ;;
    --help|-h) sed -n '2,29p' "$0"; exit 0 ;;
    *) echo "launch.sh: unknown option '$1' (before TOPOLOGY); $usage" >&2; exit 2 ;;
  esac
done
topology="${1:?$usage}"
config="${2:?$usage}"
shift 2
args=("$@")
port="${MASTER_PORT:-29500}"

die() { echo "launch.sh $topology: $*" >&2; exit 2; }

tool() {  # the named executable of GEOSEM_BIN or of the active environment, or a clear error
  local path
  if [[ -n "${GEOSEM_BIN:-}" ]]; then path="$GEOSEM_BIN/$1"; else path="$(command -v "$1" || true)"; fi
  if [[ -z "$path" || ! -x "$path" ]]; then
    echo "launch.sh: '$1' not found ${GEOSEM_BIN:+in GEOSEM_BIN=$GEOSEM_BIN }(activate the environment" \
         "where geosem is installed, or set GEOSEM_BIN to its bin folder)" >&2
    exit 2
  fi
  echo "$path"
}

gpu_count() {  # NPROC, else SLURM's GPUs of this node, else the GPUs nvidia-smi lists
  if [[ -n "${NPROC:-}" ]]; then echo "$NPROC"; return; fi
  if [[ -n "${SLURM_GPUS_ON_NODE:-}" ]]; then echo "$SLURM_GPUS_ON_NODE"; return; fi
  if ! command -v nvidia-smi >/dev/null 2>&1; then
    echo "launch.sh $topology: nvidia-smi not found, so the GPU count is unknown; set NPROC=<GPUs on" \
         "this node> (on an Ascend host use the npu8 / npu-nodes topologies)" >&2
    exit 2
  fi
  local n
  n="$(nvidia-smi -L 2>/dev/null | grep -c '^GPU' || true)"
  if [[ "$n" -lt 1 ]]; then
    echo "launch.sh $topology: nvidia-smi lists no GPU (driver? CUDA_VISIBLE_DEVICES?); set NPROC" \
         "to launch anyway" >&2
    exit 2
  fi
  echo "$n"
}

first_slurm_host() {  # the first host of SLURM_JOB_NODELIST ("node[03-05,09],gpu1" -> node03)
  local list="${SLURM_JOB_NODELIST:-${SLURM_NODELIST:-}}"
  [[ -n "$list" ]] || return 0
  if command -v scontrol >/dev/null 2>&1; then
    scontrol show hostnames "$list" | head -n 1
  elif [[ "$list" =~ ^([^,\[]+)\[([0-9]+) ]]; then
    echo "${BASH_REMATCH[1]}${BASH_REMATCH[2]}"
  else
    echo "${list%%,*}"
  fi
}

nodes() {  # sets nnodes, node_rank, master_addr, nodes_from (see the header for the order)
  if [[ -n "${NNODES:-}" ]]; then
    nnodes="$NNODES"; node_rank="${NODE_RANK:-${MACHINE_RANK:-}}"; master_addr="${MASTER_ADDR:-}"
    nodes_from="NNODES"
  elif [[ -n "${SLURM_NNODES:-}" ]]; then
    local per="${SLURM_NTASKS_PER_NODE:-1}"; per="${per%%(*}"
    [[ "$per" -le 1 ]] || die "SLURM_NTASKS_PER_NODE=$SLURM_NTASKS_PER_NODE: launch.sh starts the processes" \
      "of a node itself; run one task per node (srun --ntasks-per-node=1 launch/launch.sh ...)"
    nnodes="$SLURM_NNODES"; node_rank="${SLURM_NODEID:-}"; master_addr="${MASTER_ADDR:-$(first_slurm_host)}"
    nodes_from="SLURM"
  elif [[ -n "${PET_NNODES:-}" ]]; then
    nnodes="$PET_NNODES"; node_rank="${PET_NODE_RANK:-}"; master_addr="${MASTER_ADDR:-}"
    nodes_from="PET_NNODES"
  elif [[ -n "${WORLD_SIZE:-}" ]]; then  # Volcano / Kubeflow: one pod per node
    nnodes="$WORLD_SIZE"; node_rank="${RANK:-}"; master_addr="${MASTER_ADDR:-}"
    nodes_from="WORLD_SIZE/RANK (one pod per node)"
  else
    nnodes=1; node_rank=0; master_addr="${MASTER_ADDR:-127.0.0.1}"; nodes_from="default"
  fi
  [[ "$nnodes" =~ ^[0-9]+$ && "$nnodes" -ge 1 ]] || die "the node count '$nnodes' (from $nodes_from) is not >= 1"
  [[ -n "$node_rank" ]] || die "no node rank (from $nodes_from): set NODE_RANK (0 on the MASTER_ADDR node)"
  [[ "$node_rank" =~ ^[0-9]+$ && "$node_rank" -lt "$nnodes" ]] ||
    die "node rank '$node_rank' (from $nodes_from) must be in 0..$((nnodes - 1))"
  [[ -n "$master_addr" ]] || die "no MASTER_ADDR (from $nodes_from): set it to the address of node 0"
}

interfaces() {  # the network interfaces that are up, loopback and container bridges left out
  if [[ -n "${GEOSEM_NET_IFACES+x}" ]]; then echo "$GEOSEM_NET_IFACES"; return; fi
  local out=() dev name
  for dev in /sys/class/net/*; do
    name="${dev##*/}"
    case "$name" in lo|docker*|veth*|virbr*|br-*|cni*|flannel*|cali*|tunl*|kube*) continue ;; esac
    [[ "$(cat "$dev/operstate" 2>/dev/null || echo down)" == "up" ]] && out+=("$name")
  done
  echo "${out[*]:-}"
}

check_ifname() {  # $1: HCCL_SOCKET_IFNAME / NCCL_SOCKET_IFNAME; needed on a multi-NIC node
  local var="$1" nics
  [[ -z "${!var:-}" ]] || return 0
  read -r -a nics <<< "$(interfaces)"
  if [[ "${#nics[@]}" -gt 1 ]]; then
    die "this node has several network interfaces (${nics[*]}) and $var is not set: the collectives" \
        "may pick one the other nodes cannot reach; set $var=<the interface of the cluster network>" \
        "(and GLOO_SOCKET_IFNAME to the same)"
  fi
}

check_cann() {
  [[ -n "${ASCEND_TOOLKIT_HOME:-}" || -n "${ASCEND_HOME_PATH:-}" ]] ||
    die "CANN's environment is not set (no ASCEND_TOOLKIT_HOME / ASCEND_HOME_PATH): source its set_env.sh" \
        "first, e.g. 'source /usr/local/Ascend/ascend-toolkit/set_env.sh'"
}

run_dir() {  # the run dir, absolute: --run-dir, else <run.out_dir>/<run.name> of the resolved config
  local i
  for ((i = 0; i < ${#args[@]}; i++)); do
    case "${args[$i]}" in
      --run-dir) [[ $((i + 1)) -lt ${#args[@]} ]] && { realpath -m "${args[$((i + 1))]}"; return; } ;;
      --run-dir=*) realpath -m "${args[$i]#--run-dir=}"; return ;;
    esac
  done
  local py
  py="$(tool python)"
  "$py" -c 'import sys
from geosem.config import load_config
from geosem.train.cli_train import resolve_run_dir
over = [a for a in sys.argv[2:] if "=" in a and not a.startswith("-")]
print(resolve_run_dir(load_config(sys.argv[1], over), None).resolve())' "$config" "${args[@]}"
}

restarts() {  # --max_restarts N (and --resume auto unless given) when MAX_RESTARTS > 0
  local n="${MAX_RESTARTS:-0}"
  [[ "$n" =~ ^[0-9]+$ ]] || die "MAX_RESTARTS=$n is not a count"
  restart_args=()
  [[ "$n" -gt 0 ]] || return 0
  restart_args=(--max_restarts "$n")
  local a
  for a in "${args[@]}"; do [[ "$a" == --resume || "$a" == --resume=* ]] && return 0; done
  args+=(--resume auto)
}

single_node() {  # a one-node topology under a multi-node allocation is a mistake
  nodes
  [[ "$nnodes" -eq 1 ]] || die "$nnodes nodes (from $nodes_from), but '$topology' runs on one node; use npu-nodes"
}

envs=()  # VAR=value the command runs with
unset_vars=()  # variables of the scheduler that must not reach the processes
run() {  # run (or with --dry-run print) env [-u VAR...] [VAR=value...] "$@"
  local cmd=(env)
  local v
  for v in "${unset_vars[@]}"; do cmd+=(-u "$v"); done
  cmd+=("${envs[@]}" "$@")
  if [[ "$dry_run" -eq 1 ]]; then
    printf '%q ' "${cmd[@]}" | sed 's/ $//'
    echo
    exit 0
  fi
  exec "${cmd[@]}"
}

npu_env() {
  check_cann
  envs+=("PYTORCH_NPU_ALLOC_CONF=${PYTORCH_NPU_ALLOC_CONF:-expandable_segments:True}"
         "HCCL_CONNECT_TIMEOUT=${HCCL_CONNECT_TIMEOUT:-1200}" "HCCL_EXEC_TIMEOUT=${HCCL_EXEC_TIMEOUT:-1800}")
}

train=(-m geosem train --config "$config")
case "$topology" in
  cpu1)
    single_node; exe="$(tool python)"
    run "$exe" "${train[@]}" "${args[@]}" run.device=cpu ;;
  cpu2)  # --cpu --num_processes 2 would start ONE process: use --multi_gpu with ACCELERATE_USE_CPU
    single_node; exe="$(tool accelerate)"; restarts; logs="$(run_dir)/logs"
    envs+=(ACCELERATE_USE_CPU=1)
    run "$exe" launch --config_file "$here/accelerate_cpu_2.yaml" --multi_gpu \
      --num_processes "${NPROC:-2}" --main_process_port "$port" "${restart_args[@]}" --tee 3 \
      --log_dir "$logs" "${train[@]}" "${args[@]}" run.device=cpu ;;
  cpu2-torchrun)
    single_node; exe="$(tool torchrun)"; restarts; logs="$(run_dir)/logs"
    envs+=(ACCELERATE_USE_CPU=1)
    run "$exe" --nproc_per_node "${NPROC:-2}" --master_port "$port" "${restart_args[@]}" \
      --tee 3 --log-dir "$logs" "${train[@]}" "${args[@]}" run.device=cpu ;;
  npu8)
    single_node; npu_env; exe="$(tool accelerate)"; restarts; logs="$(run_dir)/logs"
    run "$exe" launch --config_file "$here/accelerate_npu_8.yaml" --num_processes "${NPROC:-8}" \
      --main_process_port "$port" "${restart_args[@]}" --tee 3 --log_dir "$logs" \
      "${train[@]}" "${args[@]}" run.device=npu ;;
  npu-nodes)
    nodes; npu_env; exe="$(tool accelerate)"; restarts; logs="$(run_dir)/logs"
    [[ "$nnodes" -eq 1 ]] || check_ifname HCCL_SOCKET_IFNAME
    per="${NPROC:-8}"
    [[ "$nodes_from" == WORLD_SIZE* ]] && unset_vars+=(WORLD_SIZE RANK)  # node counts, not process ranks
    run "$exe" launch --config_file "$here/accelerate_npu_multinode.yaml" \
      --num_machines "$nnodes" --num_processes "$((nnodes * per))" --machine_rank "$node_rank" \
      --main_process_ip "$master_addr" --main_process_port "$port" \
      --rdzv_backend "${RDZV_BACKEND:-c10d}" "${restart_args[@]}" --tee 3 --log_dir "$logs" \
      "${train[@]}" "${args[@]}" run.device=npu ;;
  cuda)
    single_node; n="$(gpu_count)"; exe="$(tool accelerate)"; restarts; logs="$(run_dir)/logs"
    run "$exe" launch --config_file "$here/accelerate_cuda.yaml" --num_processes "$n" \
      --main_process_port "$port" "${restart_args[@]}" --tee 3 --log_dir "$logs" \
      "${train[@]}" "${args[@]}" run.device=cuda ;;
  deepspeed)
    single_node; n="$(gpu_count)"; exe="$(tool accelerate)"; restarts; logs="$(run_dir)/logs"
    run "$exe" launch --config_file "$here/accelerate_deepspeed_zero2.yaml" \
      --deepspeed_config_file "$here/deepspeed_zero2.json" --num_processes "$n" \
      --main_process_port "$port" "${restart_args[@]}" --tee 3 --log_dir "$logs" \
      "${train[@]}" "${args[@]}" ;;
  *)
    echo "unknown topology '$topology'; known: cpu1 cpu2 cpu2-torchrun npu8 npu-nodes cuda deepspeed" >&2
    exit 2 ;;
esac
