"""
The report folder of an evaluation: metrics.json, config.yaml, plots, details.npz, report.md.

``report.md`` is the human-readable part: tables of metrics.json, the protocol, the plots.
"""

import json
from pathlib import Path

import numpy as np
from overlapnet_ros.eval.metrics import RECALL_N
from overlapnet_ros.eval.plots import LABELS

PROTOCOL = """\
## Protocol

- Queries: one scan in {query_stride}, from the first with candidates; a query's candidates
  are the scans more than {exclude_recent} scans older ({thinning}). Only each query's best
  candidate counts for precision-recall.
- True loop: ground-truth overlap (eq. 3, epsilon {epsilon} m, points within {gt_range} m)
  above {loop_overlap}. Ground truth is computed for every candidate within {radius} m of the
  query (by GT position) and for every method's top {n_keep}; all other pairs count as
  non-loops.
- Precision-recall: the threshold sweeps each method's score (predicted overlap; minus the
  distance for the baselines). Precision = true loops / queries predicted; recall = true
  loops / queries with a true loop among all their candidates, the same queries for every
  method: a true loop outside the prior's gate is a miss of the prior method. AUC:
  trapezoidal area under the curve from (recall 0, precision 1); F1max: the best F1 on the
  curve.
- Prior: the {gate} gate of the propagated odometry covariance at probability {probability}
  (Mahalanobis radius {gate_radius:.2f}, the chi-square quantile) around a {place_radius} m
  place (odometry: {odometry}), then {mode} with top_k {top_k}.
- Recall@N: of the queries with a true loop, the share whose N best candidates hold one;
  recall@1% uses N = {n_1pct} (1 % of the {scans} scans).
- Yaw error: |predicted - GT yaw| (wrapped) over all computed true-loop pairs.
- ICP: the prior method's choices that are true loops (at most {max_icp}), registered by the
  detector's verifier once from the predicted yaw and once from the identity (same
  translation search), error = |t_icp - t_gt|.
- ATE: RMSE of positions after SE(3) alignment; the pose graph gets the loops the node would
  publish (gate, ranking with min_overlap, yaw-seeded ICP accepted).
"""


def _number(value, digits: int = 3) -> str:
    return '–' if value is None else f'{value:.{digits}f}'


def method_table(methods: dict) -> list[str]:
    """Markdown rows of the per-method table."""
    rows = ['| method | AUC | F1max | recall@1 (95 % interval) | recall@1% | queries with a '
            'loop |', '| --- | --- | --- | --- | --- | --- |']
    for name, m in methods.items():
        low, high = m.get('recall_at_1_ci95', (None, None))
        interval = f' ({_number(low, 2)}–{_number(high, 2)})' if low is not None else ''
        rows.append(f"| {LABELS.get(name, name)} | {_number(m['auc'])} | "
                    f"{_number(m['f1max'])} | {_number(m['recall_at_1'])}{interval} | "
                    f"{_number(m['recall_at_1pct'])} | {m['n_with_loop']} / "
                    f"{m['n_queries']} |")
    return rows


def runtime_table(runtime: dict) -> list[str]:
    """Markdown rows of the per-stage runtime table (ms)."""
    rows = ['| stage | median | p95 | max | samples |', '| --- | --- | --- | --- | --- |']
    for stage, t in runtime.items():
        rows.append(f"| {stage} | {_number(t['median'], 2)} | {_number(t['p95'], 2)} | "
                    f"{_number(t['max'], 2)} | {t['n']} |")
    return rows


def write_report(path, metrics: dict, plots: list[str]) -> Path:
    """Write report.md from a metrics.json dict and the PNG file names next to it."""
    seq, ev = metrics['sequence'], metrics['config']['evaluation']
    prior, gt = metrics['config']['prior_selector'], ev['ground_truth']
    yaw, icp, ate, loops = (metrics['yaw_error_deg'], metrics['icp_error_m'],
                            metrics['ate_m'], metrics['loops'])
    gate = metrics['prior_gate']
    lines = ['# Loop-closure evaluation', '',
             f"{seq['scans']} scans, {seq['queries']} queries, {seq['ground_truth_pairs']} "
             f"ground-truth pairs ({seq['true_loop_pairs']} true loops).", '',
             '## Loop closure detection', ''] + method_table(metrics['methods']) + [
        '', '## Yaw, ICP, mapping', '',
        f"- Prior gate ({gate['gate']}, p {gate['gate_probability']}, place "
        f"{gate['place_radius_m']} m): {gate['queries_keeping_a_loop']}"
        f" of the {gate['queries_with_loop']} queries with a true loop keep one inside it; "
        'Mahalanobis distance of the true-loop pairs: median '
        f"{_number(gate['true_loop_mahalanobis']['median'], 1)}, min "
        f"{_number(gate['true_loop_mahalanobis']['min'], 1)}.",
        f"- Yaw error over {yaw['n']} true-loop pairs: {_number(yaw['mean'], 2)}° ± "
        f"{_number(yaw['std'], 2)}° (median {_number(yaw['median'], 2)}°, "
        f"{_number(yaw['within_5deg'], 3)} within 5°); "
        + '; '.join(f"{name.replace('_', ' ')} {_number(part['mean'], 2)}° ± "
                    f"{_number(part['std'], 2)}° ({part['n']} pairs, "
                    f"{_number(part['within_5deg'], 3)} within 5°)"
                    for name, part in yaw.get('by_heading', {}).items()) + '.',
        f"- ICP translation error on {icp['n']} true loops, median (mean): identity "
        f"{_number(icp['identity']['median'], 2)} m ({_number(icp['identity']['mean'], 2)} "
        f"m), yaw-seeded {_number(icp['yaw_seeded']['median'], 2)} m "
        f"({_number(icp['yaw_seeded']['mean'], 2)} m); within 1 m: "
        f"{_number(icp['identity']['within_1m'], 2)} vs "
        f"{_number(icp['yaw_seeded']['within_1m'], 2)}.",
        f"- ATE ({ate['odometry_source']} odometry): {_number(ate['odometry'], 2)} m alone, "
        f"{_number(ate['pose_graph'], 2)} m with the pose graph; {loops['verified']} loops "
        f"verified ({loops['true']} true), {loops['in_graph']} kept by the graph.",
        '', '## Runtime (ms)', '',
        'embed: images + leg per scan; heads_no_prior: all candidates of a query; '
        'heads_gated_estimate: per-candidate time x gated candidates (what the node spends); '
        'verify: one ICP verification.', ''] + runtime_table(metrics['runtime_ms'])
    lines += ['', PROTOCOL.format(
        query_stride=ev['query_stride'], exclude_recent=ev['exclude_recent'],
        thinning=('all of them' if ev['max_candidates'] is None else
                  f"thinned evenly to at most {ev['max_candidates']}"),
        epsilon=gt['epsilon_m'], gt_range=gt['max_range_m'], loop_overlap=ev['loop_overlap'],
        radius=ev['loop_radius_m'], n_keep=max(25, seq['database_1pct']),
        gate=prior['gate'], probability=prior['gate_probability'],
        gate_radius=gate['gate_radius'], place_radius=prior['place_radius_m'],
        odometry=ev['odometry'],
        mode=prior['mode'], top_k=prior['top_k'], n_1pct=seq['database_1pct'],
        scans=seq['scans'], max_icp=ev['max_icp'])]
    lines += ['## Plots', ''] + [f'![{name}]({name})' for name in plots]
    lines += ['', 'All numbers: `metrics.json`; settings: `config.yaml` (pass it back with '
              '`--config`); per-query data: `details.npz`.', '']
    path = Path(path)
    path.write_text('\n'.join(lines))
    return path


def strict_json(value):
    """Replace NaN and inf by None everywhere, so metrics.json is strict JSON."""
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def write_outputs(out_dir, metrics, methods, scoring, truth, gt_poses, optimised, loops,
                  yaw, icp_rows, map_query) -> Path:
    """
    Write metrics.json, config.yaml, the plots, details.npz and report.md to ``out_dir``.

    methods: name -> metrics.summarise output (+ first_hit, scores); scoring: the
    ScoringPass; truth: the PairTruth; loops: [(query, match, LoopClosure)]; yaw: (GT
    overlaps, errors); icp_rows: (M, 5). Returns the folder.
    """
    import yaml
    from overlapnet_ros.eval import plots
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / 'metrics.json').write_text(json.dumps(metrics, indent=2))
    (out / 'config.yaml').write_text(yaml.safe_dump(
        {'detector': metrics['config']['detector'],
         'evaluation': metrics['config']['evaluation']}, sort_keys=False))
    curves = {name: (m['curve'].recall, m['curve'].precision) for name, m in methods.items()}
    recall = {name: m['recall_at_n'][:len(RECALL_N)] for name, m in methods.items()}
    written = [plots.plot_pr_curves(out / 'pr_curves.png', curves),
               plots.plot_recall_at_n(out / 'recall_at_n.png', RECALL_N, recall)]
    if map_query is not None:
        k = int(np.flatnonzero(scoring.queries == map_query)[0])
        cand = scoring.candidates[k]
        written.append(plots.plot_overlap_map(
            out / 'overlap_map.png', gt_poses[:, :3, 3], map_query, cand,
            scoring.overlaps[k], truth.lookup(map_query, cand)))
    written.append(plots.plot_trajectories(out / 'trajectories.png', gt_poses,
                                           scoring.poses, optimised,
                                           [(q, j) for q, j, _ in loops]))
    written.append(plots.plot_yaw_error(out / 'yaw_error.png', *yaw[:2]))
    written.append(plots.plot_icp_error(out / 'icp_error.png', icp_rows[:, 2], icp_rows[:, 3],
                                        icp_rows[:, 4]))
    np.savez_compressed(
        out / 'details.npz', queries=scoring.queries, gt_pairs=truth.pairs,
        gt_overlaps=truth.values, odometry_poses=scoring.poses, pose_graph_poses=optimised,
        gt_poses=gt_poses, loops=np.array([(q, j) for q, j, _ in loops]).reshape(-1, 2),
        icp=icp_rows, yaw_overlap=yaw[0], yaw_error_deg=yaw[1],
        **{f'{name}_scores': m['scores'] for name, m in methods.items()},
        **{f'{name}_first_hit': m['first_hit'] for name, m in methods.items()})
    write_report(out / 'report.md', metrics, [p.name for p in written if p is not None])
    return out
