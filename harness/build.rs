//! Link-time RUNPATH to the libpython pyo3 built against (pyenv's, not Debian's), for the
//! binary whose `worker` subcommand embeds Python. A library's build script cannot set link
//! arguments for its dependents' binaries, so this lives here as well as in envs/.
//!
//! Also embeds the git revision the binary is built from (`GEOPREDICT_GIT_REVISION`, with
//! `-dirty` for uncommitted changes): results are stamped with what ran, not with whatever the
//! source tree holds when it runs.
use std::path::Path;
use std::process::Command;

fn main() {
    pyo3_build_config::add_libpython_rpath_link_args();
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");

    // The variable cargo sets for this run, not `env!` (baked in when the script was compiled):
    // one target dir serves several clones, and a script compiled for another clone would
    // look for .git there, find none, stamp "unknown" and never run again.
    let root = Path::new(&std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR")).join("..");
    let git = |args: &[&str]| Command::new("git").arg("-C").arg(&root).args(args).output().ok().filter(|o| o.status.success());
    let revision = match git(&["rev-parse", "--short=12", "HEAD"]) {
        Some(rev) => {
            let rev = String::from_utf8_lossy(&rev.stdout).trim().to_string();
            let dirty = git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|o| !o.stdout.is_empty());
            if dirty { format!("{rev}-dirty") } else { rev }
        }
        None => "unknown".to_string(),
    };
    println!("cargo:rustc-env=GEOPREDICT_GIT_REVISION={revision}");
    // A new commit, a checkout, or an edit to any source the binary is built from.
    for p in [".git/HEAD", ".git/index", ".git/refs/heads", "harness/src", "policy/src", "envs/src", "envs/python", "tasks", "Cargo.lock"] {
        let path = root.join(p);
        if path.exists() {
            println!("cargo:rerun-if-changed={}", path.display());
        }
    }
}
