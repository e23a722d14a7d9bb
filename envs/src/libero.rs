//! The pyo3 bridge to one LIBERO task env (`python/libero_bridge.py`).
//!
//! Everything here must run on the thread that started Python and built the env: an EGL
//! context is current on one thread only, and stepping from another renders blank frames.

use std::ffi::CString;

use anyhow::{bail, Context, Result};
use numpy::{PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyList, PyModule};

use crate::messages::{CameraObs, EnvSpec, ExpertSpec, ExpertStep, FixturePose, Observation, TaskInfo};
use crate::pyenv::PythonEnv;

const BRIDGE_SOURCE: &str = include_str!("../python/libero_bridge.py");
pub const EXPERT_SOURCE: &str = include_str!("../python/libero_expert.py");

/// Makes the venv importable in the embedded interpreter and loads the bridge module.
/// `site.addsitedir` (not PYTHONHOME) so .pth files are processed and the stdlib stays the
/// interpreter's own.
pub fn load_bridge<'py>(py: Python<'py>, env: &PythonEnv) -> Result<Bound<'py, PyModule>> {
    let site_packages = env.site_packages()?;
    let site = py.import("site")?;
    site.call_method1("addsitedir", (site_packages.to_string_lossy().as_ref(),))?;
    let sys = py.import("sys")?;
    // Anything that re-launches sys.executable (multiprocessing, subprocess) must get the venv.
    sys.setattr("executable", env.python().to_string_lossy().as_ref())?;
    sys.setattr("argv", PyList::new(py, ["geopredict-eval-worker"])?)?;
    // The bridge imports the expert by name; register it in sys.modules first.
    let expert = PyModule::from_code(py, &CString::new(EXPERT_SOURCE)?, c"libero_expert.py", c"libero_expert")
        .map_err(|e| py_error(py, e))
        .context("loading envs/python/libero_expert.py")?;
    sys.getattr("modules")?.set_item("libero_expert", expert)?;
    let code = CString::new(BRIDGE_SOURCE)?;
    let module = PyModule::from_code(py, &code, c"libero_bridge.py", c"libero_bridge")
        .map_err(|e| py_error(py, e))
        .context("loading envs/python/libero_bridge.py")?;
    Ok(module)
}

/// Turns a Python exception into an error carrying its traceback.
pub fn py_error(py: Python<'_>, err: PyErr) -> anyhow::Error {
    let tb = err.traceback(py).and_then(|tb| tb.format().ok()).unwrap_or_default();
    anyhow::anyhow!("{tb}{err}")
}

/// One built env and what it was built for.
pub struct LiberoEnv<'py> {
    env: Bound<'py, PyAny>,
    pub spec: EnvSpec,
    pub task: TaskInfo,
}

impl<'py> LiberoEnv<'py> {
    pub fn new(bridge: &Bound<'py, PyModule>, spec: &EnvSpec) -> Result<Self> {
        let py = bridge.py();
        let init_file = spec.init_states_file.as_ref().map(|p| p.to_string_lossy().into_owned());
        let env = bridge
            .getattr("LiberoTaskEnv")?
            .call1((
                spec.benchmark.as_str(),
                spec.task_index,
                spec.render_size,
                spec.cameras.clone(),
                spec.hard_reset,
                spec.fast_render,
                init_file,
            ))
            .map_err(|e| py_error(py, e))
            .with_context(|| format!("building the LIBERO env for {} task {}", spec.benchmark, spec.task_index))?;
        let task = TaskInfo {
            name: env.getattr("task_name")?.extract()?,
            instruction: env.getattr("instruction")?.extract()?,
            num_init_states: env.call_method0("num_init_states")?.extract()?,
        };
        Ok(Self { env, spec: spec.clone(), task })
    }

    /// Resets to init state `init_state_index`, with `fixtures` moved where they say first.
    pub fn reset(&self, init_state_index: usize, seed: u64, reset_sim_data: bool, fixtures: &[FixturePose]) -> Result<()> {
        let fixtures: Vec<(&str, Vec<f64>)> = fixtures.iter().map(|f| (f.body.as_str(), f.pose.to_vec())).collect();
        self.env
            .call_method1("reset", (init_state_index, seed, reset_sim_data, fixtures))
            .map_err(|e| py_error(self.env.py(), e))?;
        Ok(())
    }

    /// One env step; returns `done`.
    pub fn step(&self, action: &[f64]) -> Result<bool> {
        let py = self.env.py();
        let a = numpy::PyArray1::from_slice(py, action);
        let done = self.env.call_method1("step", (a,)).map_err(|e| py_error(py, e))?;
        Ok(done.extract()?)
    }

    /// Builds this episode's scripted expert from the current state (call after the wait steps).
    pub fn start_expert(&self, spec: &ExpertSpec) -> Result<()> {
        let py = self.env.py();
        if let Some(reason) = self.env.call_method0("expert_plan_error").map_err(|e| py_error(py, e))?.extract::<Option<String>>()? {
            bail!("the scripted expert has no plan for {} task {}: {reason}", self.spec.benchmark, self.spec.task_index);
        }
        self.env
            .call_method1("start_expert", (spec.seed, spec.noise_std, spec.randomize, spec.gain, spec.cone))
            .map_err(|e| py_error(py, e))?;
        Ok(())
    }

    /// One env step chosen by the expert; returns `done` and what the expert did.
    pub fn expert_step(&self) -> Result<(bool, ExpertStep)> {
        let py = self.env.py();
        let r = self.env.call_method0("expert_step").map_err(|e| py_error(py, e))?;
        let (done, label, executed, phase): (bool, Bound<'_, PyAny>, Bound<'_, PyAny>, String) = r.extract()?;
        Ok((done, ExpertStep { label: vec_n(&label)?, executed: vec_n(&executed)?, phase }))
    }

    /// Executes `action` while the expert labels the state it was taken in (DAgger).
    pub fn expert_label_step(&self, action: &[f64]) -> Result<(bool, ExpertStep)> {
        let py = self.env.py();
        let a = numpy::PyArray1::from_slice(py, action);
        let r = self.env.call_method1("expert_label_step", (a,)).map_err(|e| py_error(py, e))?;
        let (done, label, executed, phase): (bool, Bound<'_, PyAny>, Bound<'_, PyAny>, String) = r.extract()?;
        Ok((done, ExpertStep { label: vec_n(&label)?, executed: vec_n(&executed)?, phase }))
    }

    /// One demo of a LIBERO HDF5 file: its name, recorded states and actions.
    pub fn load_demo(&self, file: &std::path::Path, demo_index: usize) -> Result<(String, Vec<Vec<f64>>, Vec<[f64; 7]>)> {
        let py = self.env.py();
        let r = self
            .env
            .call_method1("load_demo", (file.to_string_lossy().as_ref(), demo_index))
            .map_err(|e| py_error(py, e))?;
        let (name, states, actions): (String, PyReadonlyArray2<f64>, PyReadonlyArray2<f64>) = r.extract()?;
        let states = states.as_array().rows().into_iter().map(|r| r.to_vec()).collect();
        let actions = actions.as_array().rows().into_iter().map(|r| std::array::from_fn(|i| r[i])).collect();
        Ok((name, states, actions))
    }

    /// Sets a recorded flattened MuJoCo state (LIBERO's `set_init_state`).
    pub fn set_state(&self, state: &[f64]) -> Result<()> {
        let py = self.env.py();
        let a = numpy::PyArray1::from_slice(py, state);
        self.env.call_method1("set_state", (a,)).map_err(|e| py_error(py, e))?;
        Ok(())
    }

    pub fn check_success(&self) -> Result<bool> {
        Ok(self.env.call_method0("check_success").map_err(|e| py_error(self.env.py(), e))?.extract()?)
    }

    pub fn close(self) {
        // Best effort: a failing close only leaks a GL context in a process that moves on.
        let _ = self.env.getattr("env").and_then(|e| e.call_method0("close"));
    }

    /// Reads the current observation; arrays are borrowed from numpy, flipped upright here.
    pub fn observe(&self) -> Result<Observation> {
        let py = self.env.py();
        let d = self.env.call_method0("observe").map_err(|e| py_error(py, e))?;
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
}

/// The task index and demo names of a LIBERO demonstration file (no env is built).
pub fn identify_demo_file(bridge: &Bound<'_, PyModule>, benchmark: &str, file: &std::path::Path) -> Result<(usize, Vec<String>)> {
    let py = bridge.py();
    let r = bridge
        .getattr("identify_demo_file")?
        .call1((benchmark, file.to_string_lossy().as_ref()))
        .map_err(|e| py_error(py, e))?;
    Ok(r.extract()?)
}

fn vec_n<const N: usize>(obj: &Bound<'_, PyAny>) -> Result<[f64; N]> {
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

fn read_camera(cam: &Bound<'_, PyAny>) -> Result<CameraObs> {
    let name: String = cam.get_item("name")?.extract()?;
    let rgb = cam.get_item("rgb")?.extract::<PyReadonlyArray3<u8>>()?;
    let (h, w) = (rgb.shape()[0], rgb.shape()[1]);
    let depth = cam.get_item("depth")?.extract::<PyReadonlyArray3<f32>>()?;
    if depth.shape() != [h, w, 1] || rgb.shape()[2] != 3 {
        bail!("camera {name}: rgb {:?} and depth {:?} do not match", rgb.shape(), depth.shape());
    }
    Ok(CameraObs {
        rgb: flip_rows(rgb.as_slice()?, h, w * 3),
        depth_m: flip_rows(depth.as_slice()?, h, w),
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
