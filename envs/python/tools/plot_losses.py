"""Loss curves of a `geopredict-eval train` run: losses.csv -> losses.png.

    python envs/python/tools/plot_losses.py CKPT/losses.csv CKPT/losses.png

One panel per loss (log scale) against the step, and the learning rate; each loss is drawn
raw (faint) and as a 50-step running mean. Called by `train` at every save.
"""
import csv
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def running_mean(xs, n=50):
    out, acc = [], 0.0
    for i, x in enumerate(xs):
        acc += x
        if i >= n:
            acc -= xs[i - n]
        out.append(acc / min(i + 1, n))
    return out


def main(src, dst):
    with open(src, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise SystemExit(f"{src} has no rows")
    step = [int(r["step"]) for r in rows]
    panels = [("loss_total", "L_total"), ("loss_action", "L_action"), ("loss_track", "L_track"), ("loss_depth", "L_depth"), ("lr", "learning rate")]
    panels = [(k, t) for k, t in panels if any(float(r[k]) > 0 for r in rows)]
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.2), squeeze=False)
    for ax, (key, title) in zip(axes[0], panels):
        ys = [float(r[key]) for r in rows]
        if key == "lr":
            ax.plot(step, ys, color="tab:gray")
        else:
            ax.plot(step, ys, color="tab:blue", alpha=0.25, linewidth=0.8)
            ax.plot(step, running_mean(ys), color="tab:blue", linewidth=1.5)
            ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(dst, dpi=100)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit("usage: plot_losses.py LOSSES.csv OUT.png")
    main(sys.argv[1], sys.argv[2])
