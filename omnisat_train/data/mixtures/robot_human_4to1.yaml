# The paper's mixture: robot and human data drawn 4:1 per sample.
# data_root holds one shard set per embodiment, as written by `recipes/pretokenize.py --out DATA_ROOT`.
# Several robot (or human) datasets can share the weight of their kind: list them as separate rows whose
# weights add up to the kind's share (e.g. two robot rows of weight 2 each).
name: robot_human_4to1
description: >-
  Robot demonstrations : human hand motion = 4 : 1 (share of samples), as in the OmniSAT paper's
  cross-embodiment pretraining mixture.
sources:
  - {embodiment: robot, shards: "robot/shard-*.tar", weight: 4}
  - {embodiment: human, shards: "human/shard-*.tar", weight: 1}
