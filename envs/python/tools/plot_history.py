"""Success over runs from a `geopredict-eval report --history` CSV: HISTORY.csv -> HISTORY.png.

    python envs/python/tools/plot_history.py HISTORY.csv OUT.png

One line per suite (and protocol): success % against the run's date, each point with its
Wilson 95 % interval as an error bar; regressions flagged by the report are drawn in red.
Called by `report --history`.
"""
import csv
import sys
from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main(src, dst):
    with open(src, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise SystemExit(f"{src} has no rows")
    dates = sorted({r["date"] for r in rows})
    x_of = {d: i for i, d in enumerate(dates)}
    lines = defaultdict(list)
    for r in rows:
        lines[(r["suite"], r["protocol"])].append(r)
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(dates) + 3), 4))
    for (suite, protocol), rs in sorted(lines.items()):
        rs.sort(key=lambda r: r["date"])
        x = [x_of[r["date"]] for r in rs]
        y = [float(r["success_pct"]) for r in rs]
        lo = [y_ - float(r["wilson95_low_pct"]) for y_, r in zip(y, rs)]
        hi = [float(r["wilson95_high_pct"]) - y_ for y_, r in zip(y, rs)]
        label = suite if len({p for _, p in lines}) == 1 else f"{suite} ({protocol})"
        ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3, label=label)
        bad = [(xi, yi) for xi, yi, r in zip(x, y, rs) if r["regression"] == "true"]
        if bad:
            ax.scatter(*zip(*bad), s=120, facecolors="none", edgecolors="red", linewidths=2, zorder=3)
    ax.set_xticks(range(len(dates)))
    ax.set_xticklabels([d[:16].replace("T", "\n") for d in dates], fontsize=7)
    ax.set_ylim(-2, 102)
    ax.set_ylabel("success % (Wilson 95 %)")
    ax.set_title("geopredict-eval history (red ring: significant regression)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(dst, dpi=100)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit("usage: plot_history.py HISTORY.csv OUT.png")
    main(sys.argv[1], sys.argv[2])
