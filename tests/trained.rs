//! The shipped checkpoint through the README's main command (`scripts/eval.sh` with no
//! arguments, whose default arguments this test reads from the script): it loads, runs the
//! held-out init states in closed loop (with the sampler the script names, `--noise-scale 0`),
//! and succeeds at least once.

mod common;

use common::{eval_ok, records};

/// `default_args=(...)` of scripts/eval.sh.
fn readme_default_args() -> Vec<String> {
    let script = std::fs::read_to_string(geopredict_envs::pyenv::project_root().join("scripts/eval.sh")).unwrap();
    let line = script.lines().find_map(|l| l.strip_prefix("default_args=(")).expect("default_args in scripts/eval.sh");
    line.trim_end_matches(')').split_whitespace().map(str::to_string).collect()
}

#[test]
fn the_shipped_checkpoint_succeeds_on_held_out_init_states() {
    let args = readme_default_args();
    assert!(args.windows(2).any(|w| w[0] == "--policy" && w[1] == "geopredict"), "{args:?}");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let mut full: Vec<&str> = args.iter().map(String::as_str).collect();
    let root = geopredict_envs::pyenv::project_root();
    let ckpt_at = full.iter().position(|a| *a == "--checkpoint").unwrap() + 1;
    let ckpt = root.join(full[ckpt_at]).to_string_lossy().to_string();
    full[ckpt_at] = &ckpt;
    full.extend(["--rerun", "off", "--out", out.to_str().unwrap()]);
    eval_ok(&full);
    let recs = records(&out);
    assert_eq!(recs.len(), 2);
    for r in &recs {
        assert!(r["init_state_index"].as_u64().unwrap() >= 40, "held-out init states only: {r}");
    }
    let successes = recs.iter().filter(|r| r["success"] == true).count();
    assert!(successes >= 1, "the shipped checkpoint succeeded on none of {recs:?}");
}
