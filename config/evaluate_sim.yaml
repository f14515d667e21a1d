# `overlapnet evaluate sim:0 --config config/evaluate_sim.yaml --out out/eval_sim0`:
# evaluation-only settings; the detector runs with its shipped defaults (config/detector.yaml,
# the same as DetectorConfig's), which is what the node and `overlapnet demo` use too.
evaluation:
  workers: 1
  baseline_options:
    m2dp:
      max_points: 20000   # every k-th point: M2DP costs ~200 ms a scan on all 120k
