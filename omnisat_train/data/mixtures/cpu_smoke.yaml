# CPU smoke mixture over the bundled real episodes (omnisat_train/smoke/data/), pretokenized by
# `python recipes/pretokenize.py --smoke OUT` (or omnisat_train.smoke.build_smoke_shards): data_root = OUT/shards.
name: cpu_smoke
description: >-
  Bridge WidowX (real robot, one 64x64 camera view) and MediaPipe hand keypoints (real human hand, no frames),
  drawn 4:1 per sample like the paper's robot:human mixture.
sources:
  - {embodiment: robot, shards: "robot/shard-*.tar", weight: 4}
  - {embodiment: human, shards: "human/shard-*.tar", weight: 1}
