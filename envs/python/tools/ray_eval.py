"""Run one geopredict-eval evaluation as N shards on a Ray cluster, gather them and merge.

    .venv/ray/bin/python envs/python/tools/ray_eval.py --shards 4 --out results/libero_night \\
        [--address auto] [--binary PATH] [--cpus-per-shard 2] [--allow-partial] \\
        -- --suite libero --policy geopredict --checkpoint checkpoints/geopredict-small-libero-object

Everything after `--` is geopredict-eval's own arguments, without --out and --shard: each Ray
task runs `geopredict-eval ARGS --shard i/N --out <node temp>/...` on whichever node Ray picks
(so every node needs the binary at --binary and its Python stack, e.g. the same checkout path
on a shared or identical filesystem), then sends its run folder back as a tar.gz. The driver
unpacks them into OUT.shards/shard-I-of-N and runs `geopredict-eval merge OUT ...`, which refuses
missing shards or episodes unless --allow-partial. Rerunning the same command resumes: a
shard's node folder is named after the arguments, so a task that lands on the same node again
skips the episodes it finished. Without --address (and no RAY_ADDRESS) Ray starts a local
instance. Install Ray with `geopredict-eval setup --ray` (pinned in
envs/python/requirements-ray.txt).
"""
import argparse
import hashlib
import io
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile

import ray


def shard_task(binary, eval_args, index, count, tag):
    """One shard on a Ray node: run it, return (index, exit code, stderr tail, folder tar.gz)."""
    folder = os.path.join(tempfile.gettempdir(), "geopredict-ray", tag, f"shard-{index}-of-{count}")
    os.makedirs(os.path.dirname(folder), exist_ok=True)
    cmd = [binary, *eval_args, "--shard", f"{index}/{count}", "--out", folder]
    proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    tail = "\n".join(proc.stderr.strip().splitlines()[-3:])
    buf = io.BytesIO()
    if os.path.isdir(folder):
        with tarfile.open(fileobj=buf, mode="w:gz") as tar:
            for name in sorted(os.listdir(folder)):
                if name != ".lock":
                    tar.add(os.path.join(folder, name), arcname=name)
    return index, proc.returncode, tail, buf.getvalue()


def main():
    argv = sys.argv[1:]
    if "--" not in argv:
        raise SystemExit("ray_eval.py: put geopredict-eval's arguments after `--` (see the docstring)")
    split = argv.index("--")
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--shards", type=int, required=True)
    p.add_argument("--out", required=True, help="the merged run folder (must not exist yet)")
    p.add_argument("--address", default=None, help="Ray cluster address (default: RAY_ADDRESS, else a local instance)")
    p.add_argument("--binary", default=os.environ.get("GEOPREDICT_EVAL_BIN", "geopredict-eval"))
    p.add_argument("--cpus-per-shard", type=float, default=2.0, help="Ray CPUs each shard reserves (match --workers)")
    p.add_argument("--allow-partial", action="store_true", help="merge even when a shard failed")
    args = p.parse_args(argv[:split])
    eval_args = argv[split + 1 :]
    if any(a in ("--out", "--shard") or a.startswith(("--out=", "--shard=")) for a in eval_args):
        raise SystemExit("ray_eval.py: drop --out/--shard from geopredict-eval's arguments (the launcher sets them)")
    if args.shards < 1:
        raise SystemExit("ray_eval.py: --shards must be at least 1")
    if os.path.exists(args.out) and os.listdir(args.out):
        raise SystemExit(f"ray_eval.py: {args.out} already exists and is not empty; choose a new --out")
    binary = shutil.which(args.binary) or args.binary
    if not os.access(binary, os.X_OK):
        raise SystemExit(f"ray_eval.py: {args.binary} is not an executable geopredict-eval; pass --binary PATH")
    tag = hashlib.sha256("\0".join([binary, *eval_args, str(args.shards)]).encode()).hexdigest()[:12]

    ray.init(address=args.address, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(num_cpus=args.cpus_per_shard, max_retries=0)(shard_task)
    pending = [remote.remote(binary, eval_args, i, args.shards, tag) for i in range(1, args.shards + 1)]
    gathered = os.path.abspath(args.out.rstrip("/") + ".shards")
    os.makedirs(gathered, exist_ok=True)
    folders, failed = [], []
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        index, code, tail, blob = ray.get(done[0])
        folder = os.path.join(gathered, f"shard-{index}-of-{args.shards}")
        shutil.rmtree(folder, ignore_errors=True)
        os.makedirs(folder)
        with tarfile.open(fileobj=io.BytesIO(blob), mode="r:gz") as tar:
            tar.extractall(folder, filter="data")
        status = "done" if code == 0 else f"exit {code}: {tail}"
        print(f"shard {index}/{args.shards}: {status} -> {folder}", flush=True)
        if code != 0:
            failed.append(index)
        if os.path.exists(os.path.join(folder, "run.json")):
            folders.append(folder)
    ray.shutdown()
    if failed and not args.allow_partial:
        raise SystemExit(f"ray_eval.py: shard(s) {failed} failed (see above); rerun the same command to resume them, or pass --allow-partial")
    cmd = [binary, "merge", args.out, *sorted(folders)]
    if args.allow_partial:
        cmd.append("--allow-partial")
    sys.exit(subprocess.run(cmd).returncode)


if __name__ == "__main__":
    main()
