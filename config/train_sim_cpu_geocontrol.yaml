# The geometric control of config/train_sim_cpu_allcues.yaml: the same fine-tuning from the
# shipped default, same drives, pairs, schedule and steps, on depth and normals only, so
# that the all-cues model is compared with a geometric model trained exactly as long.

data:
  train: [sim:1, sim:2, sim:3, sim:dense:21, sim:dense:22, sim:suburb:31, sim:suburb:32,
          sim:open:41, sim:open:42]
  val: [sim:4, sim:suburb:33]
  sampling:
    max_candidates: 3000  # ground truth for 3000 near pairs per drive, half of them revisits
    pairs_per_bin: 300
  val_max_pairs: 400      # pair validation; the retrieval protocol runs on both drives too

model:
  channels: [range, normal]
  descriptor_dim: 256

optim:
  lr: 0.00012
  lr_decay: 0.9           # per epoch of 250 steps
  warmup_steps: 50
  steps_per_epoch: 250    # validate (pairs + retrieval) and checkpoint every 2,000 pairs
  grad_clip: 5.0

runtime:
  checkpoint_every_steps: 50
  threads: 1              # two runs side by side on the 2 cores, one thread each
