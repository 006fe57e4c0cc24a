# One GPU, no DeepSpeed. Only tiny or small models: 8.5B needs ~136 GB for weights + grads + Adam states.
#   accelerate launch --config_file launch/accelerate_1gpu.yaml recipes/emu3_finetune.py --config cpu_smoke
# Precision and gradient accumulation come from the recipe config, never from here.
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'  # quoted: bare NO is YAML 1.1 for False
use_cpu: false
num_machines: 1
num_processes: 1
machine_rank: 0
debug: false
