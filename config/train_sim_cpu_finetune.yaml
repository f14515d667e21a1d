# Stage 2 of the shipped default model (overlapnet_ros/models/MODEL_CARD.md): stage 1 is
# config/train_sim_cpu.yaml (3,000 steps, no descriptor head); this run starts from its
# last.pt (`overlapnet train --init-weights RUN1/last.pt`), adds the global descriptor head
# and trains everything at a lower learning rate. The same keys as stage 1, plus:
# model.descriptor_dim 256, optim.lr 1.2e-4, optim.warmup_steps 100.

data:
  train: [sim:1, sim:2, sim:3, sim:dense:21, sim:dense:22, sim:suburb:31, sim:suburb:32,
          sim:open:41, sim:open:42]
  val: [sim:4, sim:suburb:33]
  sampling:
    max_candidates: 3000  # ground truth for 3000 near pairs per drive, half of them revisits
    pairs_per_bin: 300
  val_max_pairs: 400      # pair validation; the retrieval protocol runs on both drives too

model:
  descriptor_dim: 256     # GeM descriptor head, InfoNCE beside the pair losses

optim:
  lr: 0.00012
  lr_decay: 0.9           # per epoch of 500 steps
  warmup_steps: 100
  steps_per_epoch: 500    # validate (pairs + retrieval) and checkpoint every 4,000 pairs
  grad_clip: 5.0

runtime:
  checkpoint_every_steps: 100
  threads: 1              # 2 busy cores: 0.76 s a step with 1 thread, 4.6 s with 2
