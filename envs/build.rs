//! Links the worker against the interpreter pyo3 found (PYO3_PYTHON or python3 on PATH) and
//! records that interpreter's path, so the project venv is created from the same CPython.
fn main() {
    pyo3_build_config::add_libpython_rpath_link_args();
    let cfg = pyo3_build_config::get();
    if let Some(exe) = cfg.executable() {
        println!("cargo:rustc-env=GEOPREDICT_BUILD_PYTHON={exe}");
    }
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
}
