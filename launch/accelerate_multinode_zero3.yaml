# 2 nodes x 8 GPUs, DeepSpeed ZeRO-3. Run the same command on every node, with that node's rank and the first
# node's address (launch/slurm_emu3_8b.sh does this under Slurm):
#   accelerate launch --config_file launch/accelerate_multinode_zero3.yaml \
#       --machine_rank $NODE_RANK --main_process_ip $MASTER_ADDR --main_process_port 29500 \
#       recipes/emu3_finetune.py --config emu3_8b
# More nodes: also pass --num_machines N --num_processes 8N. The "standard" launcher is torchrun on each node
# (the default, pdsh, would need passwordless ssh and a hostfile).
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  deepspeed_config_file: launch/ds_zero3.json
  zero3_init_flag: true
  deepspeed_multinode_launcher: standard
use_cpu: false
num_machines: 2
num_processes: 16
machine_rank: 0
main_process_port: 29500
rdzv_backend: static
same_network: true
debug: false
