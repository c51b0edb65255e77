# Several NPU nodes (here 2 x 8). Run the same command on every node with its own
# --machine_rank (0 on the node whose address is main_process_ip).
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_NPU
num_processes: 16  # all processes of all nodes
num_machines: 2
machine_rank: 0  # overridden per node: launch.sh passes --machine_rank $MACHINE_RANK
main_process_ip: 10.0.0.1  # overridden: launch.sh passes --main_process_ip $MASTER_ADDR
main_process_port: 29500
same_network: true
rdzv_backend: static
mixed_precision: "no"
