# The all-cues model (overlapnet_ros/models/MODEL_CARD_allcues.md): depth, normals,
# semantics and intensity, in the authors' channel order. Fine-tuned from the shipped
# geometric default (`overlapnet train --init-weights overlapnet_ros/models/default.pt`):
# its first-layer kernels for semantics and intensity start at zero, the semantic PCA is
# fitted on the training drives' labels and stored in the checkpoint. Same drives, pairs
# and schedule as config/train_sim_cpu_finetune.yaml; the geometric control run is this
# config with model.channels [range, normal] (config/train_sim_cpu_geocontrol.yaml).

data:
  train: [sim:1, sim:2, sim:3, sim:dense:21, sim:dense:22, sim:suburb:31, sim:suburb:32,
          sim:open:41, sim:open:42]
  val: [sim:4, sim:suburb:33]
  sampling:
    max_candidates: 3000  # ground truth for 3000 near pairs per drive, half of them revisits
    pairs_per_bin: 300
  val_max_pairs: 400      # pair validation; the retrieval protocol runs on both drives too

model:
  channels: [range, normal, semantic, intensity]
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
