# The config that trained the shipped default model (overlapnet_ros/models/MODEL_CARD.md) on
# the built-in simulator, on the 2-core CPU (the command is in the model card). Only the
# keys that differ from config/train.yaml are given.

data:
  train: [sim:1, sim:2, sim:3, sim:dense:21, sim:dense:22, sim:suburb:31, sim:suburb:32,
          sim:open:41, sim:open:42]
  val: [sim:4, sim:suburb:33]
  sampling:
    max_candidates: 3000  # ground truth for 3000 near pairs per drive, half of them revisits
    pairs_per_bin: 300
  val_max_pairs: 400      # pair validation; the retrieval protocol runs on both drives too

model:
  descriptor_dim: 0       # stage 1 has no descriptor head (stage 2 adds it)

optim:
  lr: 0.0002
  lr_decay: 0.9           # per epoch of 500 steps
  warmup_steps: 200
  steps_per_epoch: 500    # validate (pairs + retrieval) and checkpoint every 4,000 pairs
  grad_clip: 5.0

runtime:
  checkpoint_every_steps: 100
  threads: 1              # 2 busy cores: 0.76 s a step with 1 thread, 4.6 s with 2
