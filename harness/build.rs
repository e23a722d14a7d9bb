//! Link-time RUNPATH to the libpython pyo3 built against (pyenv's, not Debian's), for the
//! binary whose `worker` subcommand embeds Python. A library's build script cannot set link
//! arguments for its dependents' binaries, so this lives here as well as in envs/.
fn main() {
    pyo3_build_config::add_libpython_rpath_link_args();
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
}
