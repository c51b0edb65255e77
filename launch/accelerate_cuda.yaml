# All CUDA GPUs of one node, nccl (num_processes = number of GPUs; launch.sh sets it).
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_processes: 8
num_machines: 1
machine_rank: 0
gpu_ids: all
main_process_port: 29500
mixed_precision: "no"
