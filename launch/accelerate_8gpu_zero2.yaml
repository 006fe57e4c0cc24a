# 8 GPUs on one node, DeepSpeed ZeRO-2 (optimizer states + gradients sharded, weights replicated): the default
# for emu3_8b on 8x80 GB, ~32 GB/GPU of model state (launch/README.md).
#   accelerate launch --config_file launch/accelerate_8gpu_zero2.yaml recipes/emu3_finetune.py --config emu3_8b
# Precision and gradient accumulation come from the recipe config; ds_zero2.json says "auto" for them. Do not
# add mixed_precision / gradient_accumulation_steps here: accelerate rejects them next to deepspeed_config_file.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  deepspeed_config_file: launch/ds_zero2.json
  zero3_init_flag: false
use_cpu: false
num_machines: 1
num_processes: 8
machine_rank: 0
rdzv_backend: static
same_network: true
debug: false
