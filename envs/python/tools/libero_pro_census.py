"""Which LIBERO and LIBERO-PRO benchmarks the installed LIBERO package can run: for every
benchmark it registers, the task count, and per task whether its BDDL scene file and its init
states are installed, and how many init states there are. Reads files only; builds no env.

    .venv/reference/bin/python envs/python/tools/libero_pro_census.py [--json OUT.json]

Prints one Markdown row per benchmark (docs/robustness.md holds the reference stack's table).
"complete" means every task's files are there; whether each scene also builds (its object
meshes, its goal predicates) is the env build's to say.
"""

import argparse
import contextlib
import io
import json
import os


def census():
    # LIBERO prints a line per benchmark as it builds its task lists; keep the table clean.
    with contextlib.redirect_stdout(io.StringIO()):
        from libero.libero import benchmark, get_libero_path
        import libero.libero.benchmark as registry

    bddl_root = get_libero_path("bddl_files")
    init_root = get_libero_path("init_states")
    registered = benchmark.get_benchmark_dict()
    rows = {}
    for name in registry.libero_suites:
        if name not in registered:
            rows[name] = {"registered": False}
            continue
        with contextlib.redirect_stdout(io.StringIO()):
            suite = registered[name]()
        missing_bddl, missing_init, counts = [], [], []
        for i in range(suite.n_tasks):
            task = suite.get_task(i)
            if not os.path.exists(os.path.join(bddl_root, task.problem_folder, task.bddl_file)):
                missing_bddl.append(i)
            init = os.path.join(init_root, task.problem_folder, task.init_states_file)
            if not (os.path.exists(init) or os.path.exists(init + ".npz")):
                missing_init.append(i)
                continue
            try:
                counts.append(int(len(suite.get_task_init_states(i))))
            except Exception as e:  # a file that is there but does not load
                counts.append(f"unreadable ({type(e).__name__})")
        rows[name] = {
            "registered": True,
            "tasks": suite.n_tasks,
            "missing_bddl": missing_bddl,
            "missing_init_states": missing_init,
            "init_states_per_task": sorted(set(map(str, counts))),
        }
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", help="also write the census as JSON")
    args = ap.parse_args()
    rows = census()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    print("| benchmark | tasks | scene files | init states per task | files |")
    print("|---|---:|---|---|---|")
    for name, r in rows.items():
        if not r["registered"]:
            print(f"| `{name}` | - | - | - | not registered |")
            continue
        n = r["tasks"]
        bddl = "all" if not r["missing_bddl"] else f"{n - len(r['missing_bddl'])} of {n}"
        init = ", ".join(r["init_states_per_task"]) if not r["missing_init_states"] else f"missing for {len(r['missing_init_states'])} of {n}"
        if r["missing_init_states"] and r["init_states_per_task"]:
            init += f" (others: {', '.join(r['init_states_per_task'])})"
        complete = not r["missing_bddl"] and not r["missing_init_states"] and "0" not in r["init_states_per_task"]
        files = "complete" if complete else "incomplete"
        print(f"| `{name}` | {n} | {bddl} | {init} | {files} |")


if __name__ == "__main__":
    main()
