# Two CPU processes on one machine, gloo. Start it with ACCELERATE_USE_CPU=1 and --multi_gpu:
# `accelerate launch --cpu --num_processes 2` starts only ONE process.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_CPU
use_cpu: true
num_processes: 2
num_machines: 1
machine_rank: 0
main_process_ip: 127.0.0.1
main_process_port: 29500
mixed_precision: "no"
