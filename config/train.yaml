# Default training config of `overlapnet train` (overlapnet_ros/training/config.py).
# These are the built-in defaults; a file passed with --config may give any subset.
# Unknown keys are errors. The run writes the config it used to RUN_DIR/config.yaml.

data:
  train: []             # sequences: KITTI folders, Ford folders, rosbag2, prepared folders or
                        # simulator drives sim:[ENV:]SEED[:SCANS] (ENV: town dense suburb open)
  val: []               # validation sequences, never among the training ones
  cache_dir: null       # where sequences are prepared once; null: RUN_DIR/cache
  sampling:             # training pairs per sequence (training/pairs.py)
    radius_m: 40.0      # label pairs of sensors this close ...
    max_candidates: 20000  # ... up to this many pairs (ground truth costs ~15 ms a pair)
    n_bins: 10          # overlap bins for balancing
    pairs_per_bin: 400  # at most this many pairs per bin
    far_fraction: 0.1   # plus this share of far, zero-overlap pairs
    revisit_gap: 100    # pairs this many scans apart are revisits ...
    revisit_share: 0.5  # ... and fill up to this share of the candidates and of each bin
    hard_fraction: 0.2  # plus this share of hard negatives (far look-alikes by range histogram)
    hard_per_scan: 2
    seed: 0
  augment:
    yaw_roll: true          # turn the reference sensor by a random yaw (label shifted)
    roll_step_columns: 1    # by whole columns (0.4 degrees at 900 columns) ...
    max_roll_deg: 180.0     # ... uniform up to this far either way
    sensor:                 # sensor effects on each scan (null: none)
      range_noise_m: 0.02
      dead_beams_probability: 0.3
      max_dead_beams: 4
      sector_probability: 0.3
      max_sector_deg: 60.0
      max_pixel_dropout: 0.1
  val_max_pairs: 2000   # validation pairs scored each epoch (seeded subset)
  retrieval:            # the retrieval protocol on each validation drive (null: pairs only)
    query_stride: 10
    exclude_recent: 100
    max_candidates: 200
    radius_m: 50.0      # ground truth within, 0 beyond
    loop_overlap: 0.3
  workers: 0            # DataLoader worker processes
  prepare_workers: 2    # processes for ground truth while preparing

model:                  # core/network/model.py ModelConfig; stored in every checkpoint
  architecture: circular  # circular (default) or paper (Table I, the authors' weights)
  channels: [range, normal]
  height: 64
  width: 900
  semantic_pca: null
  descriptor_dim: 256   # global descriptor (GeM head, core/network/descriptor.py); 0: none

optim:
  lr: 0.0001            # Adam (paper 1e-3 with Adagrad; Adam 1e-3 diverges here)
  lr_decay: 0.99        # per epoch, paper
  warmup_steps: 0       # linear lr ramp over the first steps
  epochs: 100           # paper: at most 100
  steps_per_epoch: null # cap an epoch at this many steps (null: every pair once)
  batch_size: 8         # pairs per step and process
  grad_clip: null       # max gradient norm
  frozen: []            # parameter prefixes kept fixed, e.g. [leg, circular_heads]
  loss:                 # training/losses.py
    overlap_loss: bce       # bce (soft-label cross entropy) or paper (eq. 8)
    yaw_loss: softmax       # softmax over the bins, or bce per bin (the authors')
    overlap_weight: 5.0     # authors' code: overlap 5 : yaw 1
    yaw_weight: 1.0
    a: 0.25                 # eq. 8: sigmoid(s (|o_hat - o| + a) - b)
    b: 12.0
    s: 24.0
    yaw_min_overlap: 0.3    # yaw is trained on pairs with more overlap (paper)
    yaw_pos_weight: null    # bce: weight of the positive bin; null: bins - 1
    yaw_label_sigma_deg: 1.0  # Gaussian yaw label of this width (0: one-hot bin)
    yaw_logits: standardized  # bce: on per-pair z-scores - offset (raw: collapses)
    yaw_z_offset: 3.0
    inbatch_negative_weight: 0.5  # cross pairs of a batch known not to overlap (circular)
    inbatch_min_distance_m: 150.0 # ... from other sequences or sensors this far apart
    descriptor_weight: 1.0        # InfoNCE of the global descriptors over the batch
    descriptor_temperature: 0.1
    descriptor_min_overlap: 0.3   # positives: pairs with more ground-truth overlap

runtime:
  device: auto          # auto (CUDA when present) / cpu / cuda
  bf16: true            # bfloat16 autocast of the legs (and the paper's delta head)
  blocked_delta_head: true  # paper: DeltaHead.forward_blocked: same function, less memory
  threads: null         # torch CPU threads per process (null: torch's default / share)
  seed: 0
  checkpoint_every_steps: 200  # also at every validation and when stopping
  max_steps: null       # stop after this many steps in total
  max_minutes: null     # stop after this much wall time (leaves room for validation)
  best_metric: retrieval_auc  # best.pt by: retrieval_auc, retrieval_recall_at_1,
                              # retrieval_two_stage_auc, retrieval_detector_recall_at_1,
                              # auc, f1_max, overlap_mae or yaw_error_mean_deg
  loop_threshold: 0.3   # a pair with more ground-truth overlap is a true loop

init_weights: null      # start from this checkpoint (e.g. from `overlapnet convert-keras`)
