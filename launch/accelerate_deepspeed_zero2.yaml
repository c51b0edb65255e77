# DeepSpeed ZeRO-2 through accelerate (launch/deepspeed_zero2.json): FP32 weights and FP32
# gradient communication; bf16 / fp16 / torch_autocast off (the model runs its own BF16 feature
# region). The trainer fills the batch sizes, gradient_clipping and the optimizer (docs/training.md).
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  deepspeed_config_file: launch/deepspeed_zero2.json
  zero3_init_flag: false
num_processes: 8
num_machines: 1
machine_rank: 0
main_process_port: 29500
