"""Paper Table 3 at small scale: reads each column's held-out evaluations under
results/ablation/<column>/ (eval/ at the protocol's seed, eval-seed<S>/ at the others; written by
scripts/ablation.sh) and prints a Markdown table: successes at the protocol's seed, successes
pooled over every seed the column ran with a Wilson 95 % interval, the column paired episode by
episode (same task, init state and seed) with the full model's column (exact two-sided McNemar
test), beside the paper's RoboCasa average success rates.

    python envs/python/tools/ablation_table.py results/ablation
"""
import glob
import json
import math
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
FULL = "full"


def wilson(k, n, z=1.959964):
    """Wilson score interval for k successes of n, as fractions."""
    p = k / n
    d = 1 + z * z / n
    centre = p + z * z / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (centre - half) / d, (centre + half) / d


def mcnemar_exact(b, c):
    """Two-sided exact McNemar p for b and c discordant pairs (binomial test at 1/2)."""
    if b + c == 0:
        return 1.0
    tail = sum(math.comb(b + c, i) for i in range(min(b, c) + 1)) / 2 ** (b + c)
    return min(1.0, 2 * tail)


def episodes(root, column):
    """{(suite, task, init state, seed): success} over the column's eval folders, and the seed that
    eval/ ran with (None when the column has no eval/)."""
    out = {}
    protocol_seed = None
    for folder in sorted(glob.glob(os.path.join(root, column, "eval*"))):
        path = os.path.join(folder, "episodes.jsonl")
        if not os.path.exists(path):
            continue
        with open(path) as f:
            for line in f:
                r = json.loads(line)
                key = (r["suite"], r["task_index"], r["init_state_index"], r["seed"])
                if key in out:
                    raise SystemExit(f"ablation_table.py: {path} repeats episode {key}; remove the duplicate run folder")
                out[key] = bool(r["success"])
                if os.path.basename(folder) == "eval":
                    protocol_seed = r["seed"]
    return out, protocol_seed


def pct(x):
    return f"{100 * x:.1f}"


def main(root):
    full, _ = episodes(root, FULL)
    # Every folder is read before anything is printed: a bad one leaves no half table behind.
    rows = [
        "| column | protocol seed | all seeds | success % | Wilson 95 % | paired with full: only this / only full, exact McNemar p "
        "| paper (RoboCasa avg SR) | final L_action |",
        "|---|---:|---:|---:|---|---|---:|---:|",
    ]
    for name, label, paper in COLUMNS:
        eps, protocol_seed = episodes(root, name)
        if not eps:
            rows.append(f"| {label} | not run | | | | | {paper} | |")
            continue
        at_protocol = [s for (_, _, _, seed), s in eps.items() if seed == protocol_seed]
        seeds = sorted({seed for (_, _, _, seed) in eps})
        k, n = sum(eps.values()), len(eps)
        lo, hi = wilson(k, n)
        consecutive = len(seeds) > 1 and seeds == list(range(seeds[0], seeds[-1] + 1))
        seed_text = f"{seeds[0]}-{seeds[-1]}" if consecutive else ",".join(map(str, seeds))
        protocol = f"{sum(at_protocol)} / {len(at_protocol)} (seed {protocol_seed})" if at_protocol else "-"
        shared = sorted(set(eps) & set(full))
        if name == FULL:
            paired = "-"
        elif shared:
            only_this = sum(eps[e] and not full[e] for e in shared)
            only_full = sum(full[e] and not eps[e] for e in shared)
            paired = f"{only_this} / {only_full}, p = {mcnemar_exact(only_this, only_full):.2g} ({len(shared)} episodes)"
        else:
            paired = "no shared episodes"
        loss = "-"
        train = os.path.join(root, name, "checkpoint", "train.json")
        if os.path.exists(train):
            with open(train) as f:
                t = json.load(f)
            if t.get("final_losses"):
                loss = f"{t['final_losses'][1]:.4f}"
        rows.append(
            f"| {label} | {protocol} | {k} / {n} (seed{'s' if len(seeds) > 1 else ''} {seed_text}) | {pct(k / n)} | {pct(lo)}-{pct(hi)} | {paired} "
            f"| {paper} | {loss} |"
        )
    print("\n".join(rows))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit("usage: ablation_table.py RESULTS_DIR")
    main(sys.argv[1])
