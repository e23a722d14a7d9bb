//! The embedded interpreter's side shared by both simulators: the venv made importable, the
//! stack's bridge module loaded (`python/libero_bridge.py` or `python/robocasa_bridge.py`), and
//! a bridge's observation dict read into an [`Observation`].
//!
//! Everything here must run on the thread that started Python and built the env: an EGL
//! context is current on one thread only, and stepping from another renders blank frames.

use std::ffi::{CStr, CString};

use anyhow::{bail, Context, Result};
use numpy::{PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyList, PyModule};

use crate::messages::{CameraObs, Observation};
use crate::pyenv::{PythonEnv, Stack};

const COMMON_SOURCE: &str = include_str!("../python/bridge_common.py");

/// Makes the venv importable in the embedded interpreter and loads the bridge module of its
/// stack (LIBERO's for `reference`/`current`, RoboCasa's for `robocasa`). `site.addsitedir`
/// (not PYTHONHOME) so .pth files are processed and the stdlib stays the interpreter's own.
pub fn load_bridge<'py>(py: Python<'py>, env: &PythonEnv) -> Result<Bound<'py, PyModule>> {
    let sys = py.import("sys")?;
    let version: (u32, u32) = sys.getattr("version_info")?.extract::<(u32, u32, u32, String, u32)>().map(|v| (v.0, v.1))?;
    let site_packages = env.site_packages(&format!("{}.{}", version.0, version.1))?;
    py.import("site")?.call_method1("addsitedir", (site_packages.to_string_lossy().as_ref(),))?;
    // Anything that re-launches sys.executable (multiprocessing, subprocess) must get the venv.
    sys.setattr("executable", env.python().to_string_lossy().as_ref())?;
    sys.setattr("argv", PyList::new(py, ["geopredict-eval-worker"])?)?;
    // The bridges import their helpers by name: register those in sys.modules first.
    register(py, COMMON_SOURCE, c"bridge_common.py", c"bridge_common")?;
    match env.stack {
        Stack::Reference | Stack::Current => {
            register(py, crate::libero::EXPERT_SOURCE, c"libero_expert.py", c"libero_expert")?;
            register(py, crate::libero::BRIDGE_SOURCE, c"libero_bridge.py", c"libero_bridge")
        }
        Stack::RoboCasa => register(py, crate::robocasa::BRIDGE_SOURCE, c"robocasa_bridge.py", c"robocasa_bridge"),
    }
}

/// Runs `source` as module `name` (file name `file` in tracebacks) and puts it in sys.modules.
fn register<'py>(py: Python<'py>, source: &str, file: &CStr, name: &CStr) -> Result<Bound<'py, PyModule>> {
    let module = PyModule::from_code(py, &CString::new(source)?, file, name)
        .map_err(|e| py_error(py, e))
        .with_context(|| format!("loading envs/python/{}", file.to_string_lossy()))?;
    py.import("sys")?.getattr("modules")?.set_item(name.to_str()?, &module)?;
    Ok(module)
}

/// Turns a Python exception into an error carrying its traceback.
pub fn py_error(py: Python<'_>, err: PyErr) -> anyhow::Error {
    let tb = err.traceback(py).and_then(|tb| tb.format().ok()).unwrap_or_default();
    anyhow::anyhow!("{tb}{err}")
}

/// A bridge's `observe()` dict; arrays are borrowed from numpy and flipped upright here.
pub fn read_observation(d: &Bound<'_, PyAny>) -> Result<Observation> {
    let mut cameras = Vec::new();
    for cam in d.get_item("cameras")?.try_iter()? {
        cameras.push(read_camera(&cam?)?);
    }
    let kp = d.get_item("keypoints")?.extract::<PyReadonlyArray2<f64>>()?;
    let kp = kp.as_array();
    if kp.shape() != [8, 3] {
        bail!("bridge returned keypoints of shape {:?}, expected [8, 3]", kp.shape());
    }
    let mut keypoints = [[0.0; 3]; 8];
    for (k, row) in keypoints.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = kp[[k, c]];
        }
    }
    Ok(Observation {
        cameras,
        eef_pos: vec_n(&d.get_item("eef_pos")?)?,
        eef_quat_xyzw: vec_n(&d.get_item("eef_quat")?)?,
        gripper_qpos: vec_n(&d.get_item("gripper_qpos")?)?,
        joint_pos: vec_n(&d.get_item("joint_pos")?)?,
        keypoints,
        sim_state: d.get_item("sim_state")?.extract::<PyReadonlyArray1<f64>>()?.as_slice()?.to_vec(),
    })
}

pub fn vec_n<const N: usize>(obj: &Bound<'_, PyAny>) -> Result<[f64; N]> {
    let arr = obj.extract::<PyReadonlyArray1<f64>>()?;
    let s = arr.as_slice()?;
    s.try_into().map_err(|_| anyhow::anyhow!("expected {N} values, got {}", s.len()))
}

fn matrix<const R: usize, const C: usize>(obj: &Bound<'_, PyAny>) -> Result<[[f64; C]; R]> {
    let arr = obj.extract::<PyReadonlyArray2<f64>>()?;
    let a = arr.as_array();
    if a.shape() != [R, C] {
        bail!("expected a {R}x{C} matrix, got {:?}", a.shape());
    }
    let mut m = [[0.0; C]; R];
    for (r, row) in m.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = a[[r, c]];
        }
    }
    Ok(m)
}

/// One camera of `bridge_common.read_camera`; a camera without a `depth` entry gets empty `depth_m`.
fn read_camera(cam: &Bound<'_, PyAny>) -> Result<CameraObs> {
    let name: String = cam.get_item("name")?.extract()?;
    let rgb = cam.get_item("rgb")?.extract::<PyReadonlyArray3<u8>>()?;
    let (h, w) = (rgb.shape()[0], rgb.shape()[1]);
    if rgb.shape()[2] != 3 {
        bail!("camera {name}: rgb of shape {:?}, expected [{h}, {w}, 3]", rgb.shape());
    }
    let depth_m = match cam.get_item("depth") {
        Ok(depth) => {
            let depth = depth.extract::<PyReadonlyArray3<f32>>()?;
            if depth.shape() != [h, w, 1] {
                bail!("camera {name}: rgb {:?} and depth {:?} do not match", rgb.shape(), depth.shape());
            }
            flip_rows(depth.as_slice()?, h, w)
        }
        Err(e) if e.is_instance_of::<pyo3::exceptions::PyKeyError>(cam.py()) => Vec::new(),
        Err(e) => return Err(e.into()),
    };
    Ok(CameraObs {
        rgb: flip_rows(rgb.as_slice()?, h, w * 3),
        depth_m,
        intrinsics: matrix(&cam.get_item("intrinsics")?)?,
        cam_to_world: matrix(&cam.get_item("cam_to_world")?)?,
        name,
        height: h,
        width: w,
    })
}

/// OpenGL frames start at the bottom row; reversing rows makes them upright.
pub fn flip_rows<T: Copy>(data: &[T], rows: usize, row_len: usize) -> Vec<T> {
    let mut out = Vec::with_capacity(data.len());
    for r in (0..rows).rev() {
        out.extend_from_slice(&data[r * row_len..(r + 1) * row_len]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flip_rows_reverses_row_order_only() {
        let data = [1, 2, 3, 4, 5, 6];
        assert_eq!(flip_rows(&data, 3, 2), vec![5, 6, 3, 4, 1, 2]);
        assert_eq!(flip_rows(&data, 1, 6), data.to_vec());
    }
}
