# One CPU process: laptop, CI, the cpu_smoke recipe.
#   accelerate launch --config_file launch/accelerate_cpu.yaml recipes/emu3_finetune.py
# Precision and gradient accumulation come from the recipe config (train.mixed_precision, train.grad_accum_steps),
# never from here. For 2 CPU ranks use torchrun (launch/README.md): `accelerate launch --cpu --num_processes 2`
# silently starts ONE process.
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'  # quoted: bare NO is YAML 1.1 for False
use_cpu: true
num_machines: 1
num_processes: 1
machine_rank: 0
debug: false
