# DeepSpeed ZeRO-2 through accelerate, with torch_autocast bf16 (launch/deepspeed_zero2.json).
# NOT DeepSpeed's `bf16` mode: that casts the whole module, the frozen backbone included.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  deepspeed_config_file: launch/deepspeed_zero2.json
  zero3_init_flag: false
num_processes: 8
num_machines: 1
machine_rank: 0
main_process_port: 29500
