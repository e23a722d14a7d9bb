"""Paper Table 3 at small scale: reads results/ablation/<column>/eval/summary.json (written by
scripts/ablation.sh) and prints a Markdown table of success with Wilson 95 % intervals beside
the paper's RoboCasa average success rates.

    python envs/python/tools/ablation_table.py results/ablation
"""
import json
import os
import sys

# (column dir, what it adds, paper Table 3 average SR on RoboCasa)
COLUMNS = [
    ("pi0", "pi0", 42.3),
    ("history", "+ history track", 44.8),
    ("future", "+ future track", 47.2),
    ("depth_only", "future depth only (G^init)", 49.4),
    ("tracks_depth", "tracks + depth (G^init)", 50.5),
    ("full", "tracks + depth (G^total, refinement)", 52.4),
]


def main(root):
    print("| column | successes / trials | success % | Wilson 95 % | paper (RoboCasa avg SR) | final L_action |")
    print("|---|---:|---:|---|---:|---:|")
    for name, label, paper in COLUMNS:
        summary = os.path.join(root, name, "eval", "summary.json")
        train = os.path.join(root, name, "checkpoint", "train.json")
        if not os.path.exists(summary):
            print(f"| {label} | not run | | | {paper} | |")
            continue
        with open(summary) as f:
            s = json.load(f)
        row = s["overall"] if "overall" in s else s["suites"][0]
        loss = "-"
        if os.path.exists(train):
            with open(train) as f:
                t = json.load(f)
            if t.get("final_losses"):
                loss = f"{t['final_losses'][1]:.4f}"
        print(
            f"| {label} | {row['successes']} / {row['trials']} | {row['success_pct']:.1f} | "
            f"{row['wilson_low_pct']:.1f}-{row['wilson_high_pct']:.1f} | {paper} | {loss} |"
        )


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit("usage: ablation_table.py RESULTS_DIR")
    main(sys.argv[1])
