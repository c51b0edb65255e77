# One CPU process (the same as plain `geosem train`).
compute_environment: LOCAL_MACHINE
distributed_type: "NO"
use_cpu: true
num_processes: 1
num_machines: 1
machine_rank: 0
mixed_precision: "no"  # the BF16 feature region is GeoSem's own (devices.feature_region)
