# GPUs too small for ZeRO-3's ~17 GB/GPU of model state at 8 ranks (e.g. 8x24-48 GB): ZeRO-3 with optimizer
# states and weights offloaded to CPU RAM (~153 GB of pinned host RAM for 8.5B; slower steps, PCIe-bound). The optimizer
# must be deepspeed.ops.adam.DeepSpeedCPUAdam (DeepSpeed refuses a torch optimizer with offload).
#   accelerate launch --config_file launch/accelerate_zero3_offload.yaml [--num_processes N] \
#       recipes/emu3_finetune.py --config emu3_8b
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  deepspeed_config_file: launch/ds_zero3_offload.json
  zero3_init_flag: true
use_cpu: false
num_machines: 1
num_processes: 8
machine_rank: 0
rdzv_backend: static
same_network: true
debug: false
