# 8 GPUs on one node, DeepSpeed ZeRO-3 (weights sharded too; ~17 GB/GPU of model state). zero3_init_flag makes
# from_pretrained build the model already partitioned, so no rank ever holds all 8.5B weights.
#   accelerate launch --config_file launch/accelerate_8gpu_zero3.yaml recipes/emu3_finetune.py --config emu3_8b
# Precision and gradient accumulation come from the recipe config; ds_zero3.json says "auto" for them.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  deepspeed_config_file: launch/ds_zero3.json
  zero3_init_flag: true
use_cpu: false
num_machines: 1
num_processes: 8
machine_rank: 0
rdzv_backend: static
same_network: true
debug: false
