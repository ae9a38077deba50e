"""A picture of what ContactExplorer has explored: its coverage counter, cluster use, contact rates.

People tune exploration by looking at it. `plot_coverage` draws, for the most visited object-state
clusters (rows) and each finger (columns), the object's surface points coloured by the count of
their region in the counter C[s, f, k] (grey: never touched), and under them the clusters in use
and each finger's contact rate over training. A thumb that never touched anything shows as a
grey column and a flat line at zero.
"""

from __future__ import annotations

from pathlib import Path

import torch


def top_clusters(counts: torch.Tensor, k: int) -> list[int]:
    """The k clusters with the most contacts in the counter (S, F, K), most first."""
    mass = counts.sum((1, 2))
    order = torch.argsort(mass, descending=True)
    return [int(s) for s in order[:k] if mass[s] > 0] or [int(order[0])]


def plot_coverage(
    counts: torch.Tensor,
    points: torch.Tensor,
    regions: torch.Tensor,
    records: list[dict],
    path: Path,
    title: str,
    finger_names: list[str] | None = None,
    clusters: int = 3,
) -> Path:
    """Write the coverage picture (PNG, atomically) and return its path.

    counts (S, F, K) the coverage counter; points (M, 3) and regions (M,) the canonical surface
    and its region of each point; records the run's metrics (`bonus_update/...` keys).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import colors

    counts = counts.detach().double().cpu()
    pts = points.detach().cpu().numpy()
    reg = regions.detach().cpu().numpy()
    n_f = counts.shape[1]
    names = finger_names or [f"finger {i}" for i in range(n_f)]
    rows = top_clusters(counts, clusters)
    top = float(counts[rows].max())
    norm = colors.LogNorm(vmin=1.0, vmax=max(top, 2.0))
    cmap = plt.get_cmap("viridis")
    fig = plt.figure(figsize=(3.0 * max(n_f, 2), 2.9 * len(rows) + 3.2))
    grid = fig.add_gridspec(len(rows) + 1, max(n_f, 2), height_ratios=[1.0] * len(rows) + [1.1])
    # Equal axes: the object's true proportions.
    span = (pts.max(0) - pts.min(0)).max() / 2
    mid = (pts.max(0) + pts.min(0)) / 2
    for r, s in enumerate(rows):
        for f in range(n_f):
            ax = fig.add_subplot(grid[r, f], projection="3d")
            c = counts[s, f].numpy()[reg]  # (M,) the count of each point's region
            touched = c > 0
            ax.scatter(*pts[~touched].T, s=2, c="0.8", depthshade=False)
            if touched.any():
                ax.scatter(*pts[touched].T, s=4, c=cmap(norm(c[touched])), depthshade=False)
            for axis, set_lim in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
                set_lim(mid[axis] - span, mid[axis] + span)
            ax.set_axis_off()
            total = int(counts[s, f].sum())
            # Two short lines: four fingers' titles side by side must not run into each other.
            ax.set_title(f"cluster {s}, {names[f]}\n{total:,} contacts", fontsize=8)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=fig.axes, shrink=0.5, label="contacts in the region (grey: none)")
    ax = fig.add_subplot(grid[-1, : max(n_f, 2) // 2])
    for key, label in (
        ("bonus_update/clusters_in_use", "clusters in use (last rollout)"),
        ("bonus_update/clusters_with_contacts", "clusters with contacts"),
    ):
        have = [r for r in records if key in r]
        ax.plot([r["step"] for r in have], [r[key] for r in have], label=label)
    ax.set(xlabel="environment steps", ylabel="clusters", title="state clusters")
    ax.legend(fontsize=7)
    ax = fig.add_subplot(grid[-1, max(n_f, 2) // 2 :])
    for f in range(n_f):
        key = f"bonus_update/contact_rate_finger{f}"
        ax.plot(
            [r["step"] for r in records if key in r],
            [r[key] for r in records if key in r],
            label=names[f],
        )
    ax.set(xlabel="environment steps", ylabel="share of steps", title="contact rate per finger")
    ax.legend(fontsize=7)
    fig.suptitle(title)
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    tmp.replace(path)
    return path
