# 8 Ascend NPUs on one node, hccl. Needs torch-npu 2.13.0 + CANN (pip install 'geosem[npu]').
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_NPU
num_processes: 8
num_machines: 1
machine_rank: 0
gpu_ids: all
main_process_port: 29500
mixed_precision: "no"
