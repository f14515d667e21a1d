"""
Evaluation figures: PR curves, recall@N, overlap map, trajectories, yaw and ICP errors.

One query's overlap map is the paper's Fig. 4; trajectories are coloured by their error.

Every function takes plain arrays, writes one PNG and returns its Path. Figures are built
with matplotlib's object API (``Figure``, Agg canvas), never pyplot, so no display or global
backend state is involved.
"""

from pathlib import Path

from matplotlib.figure import Figure
import numpy as np

LABELS = {'ours_no_prior': 'Ours (no prior)', 'ours_prior': 'Ours, CovNearestOfTop10',
          'ours_descriptor': 'Ours, descriptor alone', 'ours_two_stage': 'Ours, two-stage',
          'ours_no_prior_icp': 'Ours (no prior) + ICP',
          'ours_two_stage_icp': 'Ours, two-stage + ICP',
          'scan_context': 'Scan Context', 'm2dp': 'M2DP', 'histogram': 'Histogram'}


def _figure(ncols: int = 1, figsize=(6, 4.5), **kwargs):
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(1, ncols, **kwargs)


def _save(fig, path) -> Path:
    path = Path(path)
    fig.savefig(path, dpi=110, bbox_inches='tight')
    return path


def plot_pr_curves(path, curves: dict) -> Path:
    """Precision over recall per method; curves: name -> (recall (T,), precision (T,))."""
    fig, ax = _figure(figsize=(6, 5))
    for name, (recall, precision) in curves.items():
        if len(recall) and np.isfinite(recall).all():
            ax.plot(np.r_[0.0, recall], np.r_[1.0, precision], label=LABELS.get(name, name),
                    lw=2 if name.startswith('ours') else 1.2)
    ax.set(xlim=(0, 1.02), ylim=(0, 1.02), xlabel='recall', ylabel='precision',
           title='precision-recall (best candidate per query)')
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc='lower left')
    else:
        ax.text(0.5, 0.5, 'no query with a true loop', ha='center', transform=ax.transAxes)
    return _save(fig, path)


def plot_recall_at_n(path, n_values, recalls: dict) -> Path:
    """Recall@N curves; recalls: name -> (len(n_values),) values."""
    fig, ax = _figure()
    for name, values in recalls.items():
        values = np.array([np.nan if v is None else v for v in values], dtype=float)
        ax.plot(n_values, values, marker='o', ms=3, label=LABELS.get(name, name))
    ax.set(xlabel='N (candidates)', ylabel='recall@N', ylim=(0, 1.02),
           title='loop candidates recall (queries with a true loop)')
    ax.grid(alpha=0.3)
    ax.legend(loc='lower right')
    return _save(fig, path)


def plot_overlap_map(path, positions: np.ndarray, query: int, candidates: np.ndarray,
                     predicted: np.ndarray, truth: np.ndarray) -> Path:
    """
    One query against its candidates on the map: predicted overlap vs ground truth.

    positions: (N, 3) GT positions (m); candidates (K,) scan indices with predicted and
    truth (K,) overlaps (NaN: not computed). Other scans are grey, the query a red star.
    """
    fig, axes = _figure(2, figsize=(12, 5.2), sharex=True, sharey=True)
    xy = positions[:, :2]
    for ax, values, title in ((axes[0], predicted, 'OverlapNet estimate'),
                              (axes[1], truth, 'ground truth (eq. 3)')):
        ax.plot(xy[:, 0], xy[:, 1], color='0.8', lw=1, zorder=0)
        dots = ax.scatter(xy[candidates, 0], xy[candidates, 1], c=values, cmap='viridis',
                          vmin=0, vmax=1, s=9, zorder=1)
        ax.scatter(*xy[query], marker='*', s=260, color='red', edgecolor='k', zorder=2,
                   label=f'query {query}')
        ax.set(title=title, xlabel='x (m)', aspect='equal')
        ax.legend(loc='upper right')
    axes[0].set_ylabel('y (m)')
    fig.colorbar(dots, ax=axes, label='overlap', shrink=0.85)
    return _save(fig, path)


def plot_trajectories(path, gt: np.ndarray, odometry: np.ndarray, optimised: np.ndarray,
                      loops=()) -> Path:
    """
    Odometry alone vs with the pose graph, SE(3)-aligned to GT, coloured by position error.

    gt, odometry, optimised: (N, 4, 4); loops: (query, match) scan index pairs, drawn on the
    optimised path.
    """
    from overlapnet_ros.core.mapping.trajectory import align
    fig, axes = _figure(2, figsize=(12, 5.2), sharex=True, sharey=True)
    panels = [(axes[0], align(odometry, gt), 'odometry alone')]
    if len(optimised) == len(gt):
        panels.append((axes[1], align(optimised, gt), 'odometry + loop closures'))
    errors = [np.linalg.norm(p[:, :3, 3] - gt[:, :3, 3], axis=1) for _, p, _ in panels]
    vmax = max(float(max(e.max() for e in errors)), 1e-3)
    for (ax, poses, title), err in zip(panels, errors):
        ax.plot(gt[:, 0, 3], gt[:, 1, 3], color='0.75', lw=3, zorder=0, label='ground truth')
        dots = ax.scatter(poses[:, 0, 3], poses[:, 1, 3], c=err, cmap='plasma', vmin=0,
                          vmax=vmax, s=4, zorder=1)
        ax.set(title=f'{title}: ATE {np.sqrt((err ** 2).mean()):.2f} m', xlabel='x (m)',
               aspect='equal')
        ax.legend(loc='upper right')
    for q, j in loops:
        if len(panels) > 1:
            p = panels[1][1][[q, j], :2, 3]
            axes[1].plot(p[:, 0], p[:, 1], color='tab:green', lw=0.8, alpha=0.6, zorder=2)
    axes[0].set_ylabel('y (m)')
    fig.colorbar(dots, ax=axes, label='position error (m)', shrink=0.85)
    return _save(fig, path)


def plot_yaw_error(path, overlap: np.ndarray, error_deg: np.ndarray) -> Path:
    """Absolute yaw error (deg) of true-loop pairs against their GT overlap."""
    fig, ax = _figure()
    ax.scatter(overlap, error_deg, s=5, alpha=0.5)
    ax.set(xlabel='ground-truth overlap', ylabel='|yaw error| (deg)', xlim=(0.25, 1.0),
           ylim=(0, max(5.0, float(np.max(error_deg, initial=0)) * 1.05)),
           title=f'yaw error over {len(error_deg)} true-loop pairs')
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_icp_error(path, overlap: np.ndarray, identity: np.ndarray,
                   yaw_seeded: np.ndarray) -> Path:
    """ICP translation error (m) from the identity vs from the predicted yaw, by overlap."""
    fig, ax = _figure()
    ax.scatter(overlap, identity, s=12, marker='x', label='identity initial guess')
    ax.scatter(overlap, yaw_seeded, s=12, marker='o', facecolors='none',
               edgecolors='tab:orange', label='predicted yaw as initial guess')
    ax.set(xlabel='ground-truth overlap', ylabel='translation error (m)', yscale='symlog',
           title=f'ICP on {len(overlap)} true loops')
    ax.grid(alpha=0.3)
    ax.legend(loc='upper right')
    return _save(fig, path)
