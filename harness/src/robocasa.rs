//! RoboCasa's 24 atomic kitchen tasks under the paper's Human-50 protocol
//! (`tasks/robocasa.toml`): the task registry (the paper's v0.2 names and abbreviations,
//! horizons, the RoboCasa365 v1.0 equivalents), which scene each trial runs, and the check that
//! a RoboCasa install with its kitchen assets is there, made before any worker starts or any
//! output is written.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use std::ops::Range;

use anyhow::{bail, ensure, Context, Result};
use geopredict_envs::messages::{EnvSpec, KitchenScene, KitchenSpec};
use geopredict_envs::pyenv::{PythonEnv, Stack};
use serde::{Deserialize, Serialize};

use crate::results::records::RoboCasaStamp;
use crate::protocol::plan::{EpisodePlan, KitchenTrial};
use crate::protocol::{ImageTransform, Protocol, SeedRule, StateLayout, SuccessRule};

pub use geopredict_envs::messages::CameraMount;

/// The paper's Table 1 (Human-50): abbreviation, task, then one column per method, and an
/// `AVERAGE` row over the 24 tasks.
const PAPER_TABLE1_CSV: &str = include_str!("../../tasks/paper/robocasa_human50_table1.csv");

/// What the paper's Human-50 evaluation fixes for every task.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoboCasaProtocol {
    pub trials: usize,
    /// (layout id, style id) of each evaluation scene.
    pub scenes: Vec<[u32; 2]>,
    pub obj_instance_split: String,
    pub generative_textures: bool,
    pub randomize_cameras: bool,
    pub controller: String,
    /// RoboCasa version ("0.2", "1.0") -> robot name in that version.
    pub robot: BTreeMap<String, String>,
    pub cameras: Vec<String>,
    pub depth_cameras: Vec<String>,
    pub image_size: usize,
    /// Where a kitchen mounts each camera on the robot, for the adapter's checks on a plain scene.
    pub camera_mounts: BTreeMap<String, CameraMount>,
}

/// One atomic task, by its v0.2 name (the paper's).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoboCasaTask {
    pub name: String,
    /// The paper's column name in Table 1.
    pub abbrev: String,
    /// Step limit (v0.2's dataset registry).
    pub horizon: usize,
    /// The RoboCasa365 (v1.0) task that stands for it where only v1.0 is installed.
    pub v1: String,
    pub v1_horizon: usize,
    /// v1.0's `fixture_id` for the door tasks whose v1.0 task takes any cabinet door.
    pub v1_fixture: Option<String>,
}

/// What the policy is fed and how often it replans (`[policy]`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySettings {
    pub replan_steps: usize,
    pub seed: u64,
    pub seed_rule: SeedRule,
    pub image_transform: ImageTransform,
    pub policy_image_size: usize,
    pub state: StateLayout,
    /// robosuite camera name -> the policy's image key.
    pub policy_cameras: BTreeMap<String, String>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Registry {
    pub protocol: RoboCasaProtocol,
    pub policy: PolicySettings,
    pub task: Vec<RoboCasaTask>,
}

/// The protocol's name in records and tables.
pub const PROTOCOL_NAME: &str = "robocasa-human50";

/// Which task names an installed RoboCasa has: `0.2` (v0.2's, the paper's) or `1.0`
/// (RoboCasa365's), from its version string.
pub fn series(version: &str) -> Result<&'static str> {
    match version.split('.').next() {
        Some("0") => Ok("0.2"),
        Some("1") => Ok("1.0"),
        _ => bail!("RoboCasa {version} is neither 0.x (the paper's v0.2 task names) nor 1.x (RoboCasa365); install one of them (README.md, \"RoboCasa\")"),
    }
}

impl RoboCasaTask {
    /// The installed series' task class and its horizon: v0.2's own, or the v1.0 task that
    /// stands for it.
    pub fn env_name(&self, series: &str) -> (&str, usize) {
        match series {
            "1.0" => (&self.v1, self.v1_horizon),
            _ => (&self.name, self.horizon),
        }
    }
}

impl Registry {
    pub fn load() -> Registry {
        toml::from_str(crate::protocol::REGISTRY_TOML).expect("tasks/robocasa.toml is valid")
    }

    /// The tasks `--tasks` names (`all`, or comma-separated indices, index ranges `a-b`, v0.2
    /// or v1.0 names, the paper's abbreviations, any case), in registry order.
    pub fn select(&self, tasks: &str) -> Result<Vec<&RoboCasaTask>> {
        if tasks == "all" {
            return Ok(self.task.iter().collect());
        }
        let n = self.task.len();
        let mut picked = vec![false; n];
        for item in tasks.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let key = item.to_ascii_lowercase();
            let range = item.split_once('-').and_then(|(a, b)| Some((a.parse::<usize>().ok()?, b.parse::<usize>().ok()?)));
            let found: Option<Vec<usize>> = match (item.parse::<usize>(), range) {
                (Ok(i), _) => (i < n).then(|| vec![i]),
                (_, Some((a, b))) => (a <= b && b < n).then(|| (a..=b).collect()),
                _ => {
                    let by_name = self.task.iter().position(|t| t.name.to_ascii_lowercase() == key || t.abbrev.to_ascii_lowercase() == key);
                    let by_v1: Vec<usize> = (0..n).filter(|&i| self.task[i].v1.to_ascii_lowercase() == key).collect();
                    if by_name.is_none() && by_v1.len() > 1 {
                        let which: Vec<&str> = by_v1.iter().map(|&i| self.task[i].name.as_str()).collect();
                        bail!("RoboCasa v1.0's {item} stands for {}: name one of them", which.join(" and "));
                    }
                    by_name.or(by_v1.first().copied()).map(|i| vec![i])
                }
            };
            let Some(found) = found else {
                bail!(
                    "unknown RoboCasa task {item:?}: pass indices 0-{}, a task name (PnPCounterToCab, ...) or the paper's abbreviation (\"PnP CTC1\", ...); tasks/robocasa.toml lists them",
                    n - 1
                );
            };
            found.into_iter().for_each(|i| picked[i] = true);
        }
        if !picked.contains(&true) {
            bail!("--tasks names no RoboCasa task");
        }
        Ok(self.task.iter().zip(picked).filter(|(_, p)| *p).map(|(t, _)| t).collect())
    }

    /// The run's protocol for an install of `series`: the policy settings above, the env's
    /// cameras and size, and each task's step limit by the name the install runs it under. The
    /// hash covers this whole file (scenes, robot, object split), not only these fields.
    pub fn protocol(&self, series: &str) -> Protocol {
        let p = &self.policy;
        Protocol {
            name: PROTOCOL_NAME.to_string(),
            description: format!(
                "RoboCasa Human-50 ({} task names): {} trials per task over {} fixed scenes, object split {}, {} px cameras, replan every {} steps",
                if series == "1.0" { "RoboCasa365 v1.0" } else { "v0.2" },
                self.protocol.trials,
                self.protocol.scenes.len(),
                self.protocol.obj_instance_split,
                self.protocol.image_size,
                p.replan_steps
            ),
            // RoboCasa's rollouts act from the first step: the kitchen worker has no wait phase.
            wait_steps: 0,
            wait_action: Vec::new(),
            replan_steps: p.replan_steps,
            default_trials: self.protocol.trials,
            seed: p.seed,
            seed_rule: p.seed_rule,
            success: SuccessRule::Done,
            render_size: self.protocol.image_size,
            cameras: self.protocol.cameras.clone(),
            hard_reset: false,
            reset_sim_data: false,
            fast_render: false,
            image_transform: p.image_transform,
            policy_image_size: p.policy_image_size,
            state: p.state,
            policy_cameras: p.policy_cameras.clone(),
            max_steps: self.task.iter().map(|t| t.env_name(series)).map(|(n, h)| (n.to_string(), h)).collect(),
            fixture_poses: None,
            task_registry: Some("robocasa".into()),
        }
    }

    /// The (layout, style) scene trial `trial` runs: scenes in turn, so any multiple of their
    /// number of trials is exactly stratified (50 trials: 10 per scene).
    pub fn scene_for_trial(&self, trial: usize) -> [u32; 2] {
        self.protocol.scenes[trial % self.protocol.scenes.len()]
    }
}

/// One row of the paper's layout: success % per task in Table 1's column order (`None`: the
/// task was not run), and the average over the tasks the table holds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LayoutRow {
    pub method: String,
    pub pct: Vec<Option<f64>>,
    pub average: Option<f64>,
}

/// A run's RoboCasa results as the paper prints them: the 24 abbreviations in Table 1's order
/// and the average, our row first, then the paper's four methods.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PaperLayout {
    pub columns: Vec<String>,
    /// How many of the 24 tasks this run holds. Below 24, every row's average is over those
    /// tasks only, so the rows stay comparable (the paper's own average is over all 24).
    pub tasks_run: usize,
    pub rows: Vec<LayoutRow>,
}

/// Lays out `ours` (task name as a record holds it -> (successes, trials)) beside the paper's
/// Table 1. A name that is no RoboCasa task is an error (records from another suite).
pub fn paper_layout(ours_label: &str, ours: &BTreeMap<String, (usize, usize)>) -> Result<PaperLayout> {
    let registry = Registry::load();
    let mut pct: Vec<Option<f64>> = vec![None; registry.task.len()];
    for (name, &(successes, trials)) in ours {
        let picked = registry.select(name).with_context(|| format!("a RoboCasa record names task {name:?}"))?;
        ensure!(picked.len() == 1, "a RoboCasa record names {name:?}, which is not one task");
        let i = registry.task.iter().position(|t| t == picked[0]).unwrap();
        pct[i] = (trials > 0).then(|| 100.0 * successes as f64 / trials as f64);
    }
    let run: Vec<usize> = (0..pct.len()).filter(|&i| pct[i].is_some()).collect();
    let mean_over_run = |v: &[Option<f64>]| -> Option<f64> {
        (!run.is_empty()).then(|| run.iter().map(|&i| v[i].unwrap_or(0.0)).sum::<f64>() / run.len() as f64)
    };
    let mut rows = vec![LayoutRow { method: ours_label.to_string(), average: mean_over_run(&pct), pct }];

    let mut csv = csv::Reader::from_reader(PAPER_TABLE1_CSV.as_bytes());
    let methods: Vec<String> = csv.headers()?.iter().skip(2).map(String::from).collect();
    let mut paper: Vec<Vec<Option<f64>>> = vec![vec![None; registry.task.len()]; methods.len()];
    let mut paper_average: Vec<Option<f64>> = vec![None; methods.len()];
    for line in csv.records() {
        let line = line?;
        let values: Vec<f64> = line.iter().skip(2).map(|v| v.parse().with_context(|| format!("paper Table 1 value {v:?}"))).collect::<Result<_>>()?;
        let slot = registry.task.iter().position(|t| t.abbrev == line[0]);
        for (m, v) in values.into_iter().enumerate() {
            match slot {
                Some(i) => paper[m][i] = Some(v),
                None if &line[0] == "AVERAGE" => paper_average[m] = Some(v),
                None => bail!("paper Table 1 has an unknown column {:?}", &line[0]),
            }
        }
    }
    for ((method, values), average_24) in methods.into_iter().zip(paper).zip(paper_average) {
        let average = if run.len() == registry.task.len() { average_24 } else { mean_over_run(&values) };
        rows.push(LayoutRow { method, pct: values, average });
    }
    Ok(PaperLayout { columns: registry.task.iter().map(|t| t.abbrev.clone()).collect(), tasks_run: run.len(), rows })
}

impl PaperLayout {
    /// A Markdown table, 24 task columns and the average, one row per method.
    pub fn markdown(&self) -> String {
        let avg = if self.tasks_run == self.columns.len() { "Avg".to_string() } else { format!("Avg ({} of {} tasks)", self.tasks_run, self.columns.len()) };
        let mut md = format!("| method | {} | {avg} |\n|---|{}---:|\n", self.columns.join(" | "), "---:|".repeat(self.columns.len()));
        let cell = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.1}"));
        for r in &self.rows {
            let cells: Vec<String> = r.pct.iter().map(|&v| cell(v)).collect();
            md.push_str(&format!("| {} | {} | {} |\n", r.method, cells.join(" | "), cell(r.average)));
        }
        md
    }
}

/// A RoboCasa install the harness can drive: its interpreter, package folder and version.
#[derive(Debug, Clone, PartialEq)]
pub struct Install {
    pub python: PathBuf,
    pub package_dir: PathBuf,
    pub version: String,
}

/// The asset folders, under the package's `models/assets`, that RoboCasa's download fills;
/// an env cannot be built without them.
pub const ASSET_FOLDERS: [&str; 3] = ["textures", "fixtures", "objects/objaverse"];

/// The interpreter of the user's RoboCasa stack: `$GEOPREDICT_ROBOCASA_PYTHON`, else
/// `.venv/robocasa/bin/python` in the checkout.
pub fn python(root: &Path) -> Option<PathBuf> {
    match std::env::var_os("GEOPREDICT_ROBOCASA_PYTHON") {
        Some(p) if !p.is_empty() => Some(PathBuf::from(p)),
        _ => Some(root.join(".venv/robocasa/bin/python")).filter(|p| p.exists()),
    }
}

/// Finds RoboCasa and its kitchen assets, or says in one line what is missing and how to get it.
pub fn check_install(python: Option<&Path>) -> Result<Install> {
    let Some(python) = python else {
        bail!(
            "RoboCasa is not installed: no .venv/robocasa and no $GEOPREDICT_ROBOCASA_PYTHON; install RoboCasa and its kitchen assets as README.md's \"RoboCasa\" section says, then run again"
        );
    };
    let probe = "import os, robocasa; print(os.path.dirname(robocasa.__file__)); print(getattr(robocasa, '__version__', 'unknown'))";
    let out = Command::new(python).args(["-c", probe]).output().with_context(|| format!("RoboCasa's Python {} does not start; fix $GEOPREDICT_ROBOCASA_PYTHON", python.display()))?;
    if !out.status.success() {
        bail!("{} cannot import robocasa; install RoboCasa into that environment (README.md, \"RoboCasa\") and run again", python.display());
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let mut lines = text.lines();
    let (Some(dir), Some(version)) = (lines.next(), lines.next()) else {
        bail!("{} printed no robocasa location; reinstall RoboCasa", python.display());
    };
    let package_dir = PathBuf::from(dir.trim());
    let assets = package_dir.join("models/assets");
    for folder in ASSET_FOLDERS {
        let path = assets.join(folder);
        let filled = std::fs::read_dir(&path).map(|mut d| d.next().is_some()).unwrap_or(false);
        if !filled {
            bail!(
                "RoboCasa {} has no kitchen assets: {} is missing or empty; download them with `{} -m robocasa.scripts.download_kitchen_assets` and run again",
                version.trim(),
                path.display(),
                python.display()
            );
        }
    }
    Ok(Install { python: python.to_path_buf(), package_dir, version: version.trim().to_string() })
}

impl Install {
    /// The worker's Python environment: the folder above the interpreter's `bin/` (a venv or a
    /// conda env; the worker checks its Python version against the embedded one).
    pub fn python_env(&self) -> Result<PythonEnv> {
        let venv = self.python.parent().and_then(Path::parent).filter(|d| d.join("lib").is_dir()).with_context(|| {
            format!("{} is not inside a venv or conda env (no lib/ beside its bin/); point $GEOPREDICT_ROBOCASA_PYTHON at that environment's bin/python", self.python.display())
        })?;
        Ok(PythonEnv { stack: Stack::RoboCasa, venv: venv.to_path_buf() })
    }
}

/// A `--suite robocasa` run: the install found, the task names it has, the tasks picked.
#[derive(Debug, Clone, PartialEq)]
pub struct RoboCasaRun {
    pub install: Install,
    /// `0.2` or `1.0` ([`series`]).
    pub series: String,
    /// Registry indices, in registry order.
    pub tasks: Vec<usize>,
}


impl RoboCasaRun {
    pub fn stamp(&self) -> RoboCasaStamp {
        RoboCasaStamp { version: self.install.version.clone(), task_names: self.series.clone(), package_dir: self.install.package_dir.clone() }
    }

    /// One episode per task and trial, tasks in registry order: trial k of every task runs
    /// scene k mod 5 with seed `protocol.episode_seed(k)`, so the same trial index is the same
    /// kitchen for every task and every policy. Step limits come from `protocol.max_steps`
    /// (`--max-steps` overrides them there).
    pub fn plan(&self, protocol: &Protocol, trials: Range<usize>) -> Result<Vec<EpisodePlan>> {
        let registry = Registry::load();
        let settings = &registry.protocol;
        let robot = settings.robot.get(&self.series).with_context(|| format!("tasks/robocasa.toml names no robot for RoboCasa {}", self.series))?;
        let mut plan = Vec::new();
        for &task_index in &self.tasks {
            let task = &registry.task[task_index];
            let (env_name, _) = task.env_name(&self.series);
            let max_steps = protocol.max_steps(env_name)?;
            for trial in trials.clone() {
                let [layout_id, style_id] = registry.scene_for_trial(trial);
                let seed = protocol.episode_seed(trial);
                let spec = KitchenSpec {
                    env_name: env_name.to_string(),
                    robocasa_version: self.install.version.clone(),
                    robot: robot.clone(),
                    scene: KitchenScene::Kitchen { layout_id, style_id },
                    seed,
                    obj_instance_split: settings.obj_instance_split.clone(),
                    generative_textures: settings.generative_textures,
                    randomize_cameras: settings.randomize_cameras,
                    render_size: protocol.render_size,
                    cameras: protocol.cameras.clone(),
                    depth_cameras: settings.depth_cameras.iter().filter(|c| protocol.cameras.contains(c)).cloned().collect(),
                    fixture_id: if self.series == "1.0" { task.v1_fixture.clone() } else { None },
                };
                plan.push(EpisodePlan {
                    suite: "robocasa".into(),
                    axis: None,
                    env: EnvSpec {
                        benchmark: "robocasa".into(),
                        task_index,
                        render_size: protocol.render_size,
                        cameras: protocol.cameras.clone(),
                        hard_reset: false,
                        fast_render: false,
                        init_states_file: None,
                        instruction_task: None,
                        bddl_instruction: false,
                    },
                    init_state_index: trial,
                    seed,
                    max_steps,
                    fixtures: Vec::new(),
                    kitchen: Some(KitchenTrial { task: task.name.clone(), spec }),
                });
            }
        }
        Ok(plan)
    }
}

/// `--suite robocasa`: checks the tasks, then the install (and the task names it has), before
/// any worker starts or any output is written.
pub fn prepare_run(tasks: &str) -> Result<RoboCasaRun> {
    let registry = Registry::load();
    let picked = registry.select(tasks)?;
    let install = check_install(python(&geopredict_envs::pyenv::project_root()).as_deref())?;
    let series = series(&install.version)?.to_string();
    let tasks = picked.iter().map(|p| registry.task.iter().position(|t| t == *p).expect("picked from the registry")).collect();
    Ok(RoboCasaRun { install, series, tasks })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registry_holds_the_papers_24_tasks_in_its_column_order() {
        let reg = Registry::load();
        assert_eq!(reg.task.len(), 24);
        let paper = std::fs::read_to_string(geopredict_envs::pyenv::project_root().join("tasks/paper/robocasa_human50_table1.csv")).unwrap();
        let rows: Vec<(String, String)> = paper
            .lines()
            .skip(1)
            .filter(|l| !l.starts_with("AVERAGE"))
            .map(|l| {
                let f: Vec<&str> = l.split(',').collect();
                (f[0].to_string(), f[1].to_string())
            })
            .collect();
        let ours: Vec<(String, String)> = reg.task.iter().map(|t| (t.abbrev.clone(), t.name.clone())).collect();
        assert_eq!(ours, rows, "abbreviations and names in the paper's order");
        let names: std::collections::HashSet<&str> = reg.task.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(names.len(), 24);
        // v0.2's horizons (protocols.md): 500 but for these.
        let long = [("PnPCounterToSink", 700), ("PnPCounterToMicrowave", 600), ("OpenDoubleDoor", 1000), ("CloseDoubleDoor", 700), ("CoffeeSetupMug", 600), ("CoffeeServeMug", 600), ("CoffeePressButton", 300)];
        for t in &reg.task {
            let want = long.iter().find(|(n, _)| *n == t.name).map_or(500, |(_, h)| *h);
            assert_eq!(t.horizon, want, "{}", t.name);
            assert!(t.v1_horizon >= 200, "{t:?}");
        }
    }

    #[test]
    fn trials_are_stratified_over_the_five_scenes() {
        let reg = Registry::load();
        assert_eq!(reg.protocol.scenes, [[1, 1], [2, 2], [4, 4], [6, 9], [7, 10]]);
        let mut count: BTreeMap<[u32; 2], usize> = BTreeMap::new();
        for trial in 0..reg.protocol.trials {
            *count.entry(reg.scene_for_trial(trial)).or_default() += 1;
        }
        assert_eq!(count.len(), 5);
        assert!(count.values().all(|&n| n == 10), "{count:?}");
        assert_eq!(reg.scene_for_trial(0), [1, 1]);
        assert_eq!(reg.scene_for_trial(7), [4, 4]);
        // Every camera the protocol renders has a mount, with a unit quaternion.
        for cam in &reg.protocol.cameras {
            let mount = reg.protocol.camera_mounts.get(cam).unwrap_or_else(|| panic!("{cam} has no mount"));
            let norm: f64 = mount.quat.iter().map(|q| q * q).sum::<f64>().sqrt();
            assert!((norm - 1.0).abs() < 1e-5, "{cam}: |quat| = {norm}");
        }
    }

    #[test]
    fn tasks_are_picked_by_index_name_v1_name_or_abbreviation() {
        let reg = Registry::load();
        let names = |arg: &str| reg.select(arg).unwrap().iter().map(|t| t.name.clone()).collect::<Vec<_>>();
        assert_eq!(names("0"), ["PnPCounterToCab"]);
        assert_eq!(names("TFM, pnp ctc1"), ["PnPCounterToCab", "TurnOffMicrowave"], "registry order, any case");
        assert_eq!(names("PickPlaceCounterToCabinet"), ["PnPCounterToCab"]);
        assert_eq!(names("StartCoffeeMachine"), ["CoffeePressButton"]);
        let err = reg.select("OpenCabinet").unwrap_err().to_string();
        assert!(err.contains("OpenSingleDoor and OpenDoubleDoor"), "{err}");
        assert_eq!(names("1-2,0"), ["PnPCounterToCab", "PnPCabToCounter", "PnPCounterToSink"]);
        assert_eq!(reg.select("all").unwrap().len(), 24);
        let err = reg.select("PnPCounterToCabinet").unwrap_err().to_string();
        assert!(err.contains("unknown RoboCasa task \"PnPCounterToCabinet\"") && err.contains("abbreviation"), "{err}");
        assert!(reg.select("24").is_err() && reg.select("3-1").is_err() && reg.select(",").is_err());
    }

    #[test]
    fn a_full_run_is_averaged_as_the_paper_averages_and_unknown_tasks_are_refused() {
        let reg = Registry::load();
        // All 24 tasks (by v0.2 name, as records hold them), task i solved in i of 24 trials.
        let ours: BTreeMap<String, (usize, usize)> = reg.task.iter().enumerate().map(|(i, t)| (t.name.clone(), (i, 24))).collect();
        let layout = paper_layout("ours", &ours).unwrap();
        assert_eq!(layout.tasks_run, 24);
        assert_eq!(layout.rows.iter().map(|r| r.method.as_str()).collect::<Vec<_>>(), ["ours", "BC-Transformer", "GWM", "pi0_reproduced", "GeoPredict"]);
        assert!((layout.rows[0].average.unwrap() - 100.0 * 11.5 / 24.0).abs() < 1e-9);
        assert_eq!(layout.rows[4].average, Some(52.4), "the paper's own 24-task average");
        assert_eq!(layout.rows[4].pct[10], Some(67.6), "CB PS");
        assert!(layout.markdown().lines().nth(0).unwrap().ends_with("| TFM | Avg |"));
        assert_eq!(layout.markdown().lines().count(), 2 + 5);
        let bad: BTreeMap<String, (usize, usize)> = [("task0".to_string(), (1, 2))].into();
        let err = format!("{:#}", paper_layout("ours", &bad).unwrap_err());
        assert!(err.contains("a RoboCasa record names task \"task0\"") && err.contains("unknown RoboCasa task"), "{err}");
    }

    fn run_of(version: &str, tasks: &str) -> RoboCasaRun {
        let reg = Registry::load();
        let tasks = reg.select(tasks).unwrap().iter().map(|p| reg.task.iter().position(|t| t == *p).unwrap()).collect();
        let install = Install { python: "/env/bin/python".into(), package_dir: "/env/robocasa".into(), version: version.into() };
        RoboCasaRun { install, series: series(version).unwrap().into(), tasks }
    }

    #[test]
    fn a_run_plans_every_trial_in_its_scene_under_the_installed_versions_task_names() {
        let reg = Registry::load();
        let run = run_of("0.2.0", "PnP CTC1, OpenSingleDoor");
        let protocol = reg.protocol(&run.series);
        let plan = run.plan(&protocol, 0..50).unwrap();
        assert_eq!(plan.len(), 100);
        for (i, e) in plan.iter().enumerate() {
            let k = e.kitchen.as_ref().unwrap();
            let trial = i % 50;
            assert_eq!((e.suite.as_str(), e.env.benchmark.as_str(), e.init_state_index, e.seed), ("robocasa", "robocasa", trial, trial as u64));
            let [l, st] = reg.scene_for_trial(trial);
            assert_eq!(k.spec.scene, KitchenScene::Kitchen { layout_id: l, style_id: st });
            assert_eq!((k.spec.robot.as_str(), k.spec.obj_instance_split.as_str(), k.spec.render_size), ("PandaMobile", "B", 224));
            assert!(!k.spec.generative_textures && !k.spec.randomize_cameras && k.spec.fixture_id.is_none());
            assert_eq!(k.spec.depth_cameras, ["robot0_agentview_left", "robot0_agentview_right"]);
            assert_eq!(k.spec.cameras.len(), 3);
        }
        let names: Vec<(&str, &str, usize)> = [0, 50].iter().map(|&i| (plan[i].kitchen.as_ref().unwrap().task.as_str(), plan[i].kitchen.as_ref().unwrap().spec.env_name.as_str(), plan[i].max_steps)).collect();
        assert_eq!(names, [("PnPCounterToCab", "PnPCounterToCab", 500), ("OpenSingleDoor", "OpenSingleDoor", 500)]);
        // The same trial is the same kitchen and seed for every task.
        assert_eq!((plan[7].seed, &plan[7].kitchen.as_ref().unwrap().spec.scene), (plan[57].seed, &plan[57].kitchen.as_ref().unwrap().spec.scene));

        // Only RoboCasa365 installed: its tasks and horizons stand in, the door task keeps a
        // single door, the robot is PandaOmron; records keep the paper's names.
        let v1 = run_of("1.0.1", "PnP CTC1, OpenSingleDoor");
        let p1 = reg.protocol(&v1.series);
        let plan1 = v1.plan(&p1, 40..42).unwrap();
        let k: Vec<&KitchenTrial> = plan1.iter().map(|e| e.kitchen.as_ref().unwrap()).collect();
        assert_eq!((k[0].task.as_str(), k[0].spec.env_name.as_str(), plan1[0].max_steps), ("PnPCounterToCab", "PickPlaceCounterToCabinet", 500));
        assert_eq!((k[2].task.as_str(), k[2].spec.env_name.as_str(), plan1[2].max_steps), ("OpenSingleDoor", "OpenCabinet", 700));
        assert_eq!(k[2].spec.fixture_id.as_deref(), Some("CABINET_SINGLE_DOOR"));
        assert_eq!((k[0].spec.robot.as_str(), k[0].spec.robocasa_version.as_str(), plan1[0].init_state_index), ("PandaOmron", "1.0.1", 40));
        assert_eq!(k[0].spec.scene, KitchenScene::Kitchen { layout_id: 1, style_id: 1 }, "trial 40: scene 40 mod 5");

        // Both protocols are the registry's, hashed with it, and differ by version; a step
        // limit override reaches every trial.
        assert_ne!(protocol.hash(), p1.hash());
        assert_eq!((protocol.name.as_str(), protocol.replan_steps, protocol.default_trials, protocol.wait_steps), (PROTOCOL_NAME, 5, 50, 0));
        let mut unregistered = protocol.clone();
        unregistered.task_registry = None;
        assert_ne!(protocol.hash(), unregistered.hash(), "the registry's text is part of the hash");
        let mut short = protocol.clone();
        short.max_steps.values_mut().for_each(|v| *v = 12);
        assert!(run.plan(&short, 0..2).unwrap().iter().all(|e| e.max_steps == 12));
        assert_eq!(protocol.policy_cameras.len(), 3);
        let err = series("2.1").unwrap_err().to_string();
        assert!(err.contains("neither 0.x") && err.contains("README.md"), "{err}");
        assert!(series("unknown").is_err());
    }

    #[test]
    fn a_missing_install_or_missing_assets_is_one_line_naming_the_fix() {
        let err = check_install(None).unwrap_err().to_string();
        assert!(err.contains("RoboCasa is not installed") && err.contains("README.md"), "{err}");
        assert!(!err.contains('\n'));
        // An interpreter with a robocasa package whose asset folders were never downloaded
        // (what pip installs: the code without the kitchens).
        let dir = tempfile::tempdir().unwrap();
        let pkg = dir.path().join("site/robocasa");
        std::fs::create_dir_all(pkg.join("models/assets/textures")).unwrap();
        std::fs::write(pkg.join("__init__.py"), "__version__ = '0.2.0'\n").unwrap();
        let python = dir.path().join("python");
        std::fs::write(&python, format!("#!/bin/sh\nPYTHONPATH={} exec python3 \"$@\"\n", dir.path().join("site").display())).unwrap();
        let mut perms = std::fs::metadata(&python).unwrap().permissions();
        std::os::unix::fs::PermissionsExt::set_mode(&mut perms, 0o755);
        std::fs::set_permissions(&python, perms).unwrap();
        let err = check_install(Some(&python)).unwrap_err().to_string();
        assert!(err.contains("RoboCasa 0.2.0 has no kitchen assets"), "{err}");
        assert!(err.contains("models/assets/textures is missing or empty") && err.contains("-m robocasa.scripts.download_kitchen_assets"), "{err}");
        // With every asset folder filled, the install is found.
        for folder in ASSET_FOLDERS {
            std::fs::create_dir_all(pkg.join("models/assets").join(folder).join("x")).unwrap();
        }
        let install = check_install(Some(&python)).unwrap();
        assert_eq!((install.version.as_str(), install.package_dir.canonicalize().unwrap()), ("0.2.0", pkg.canonicalize().unwrap()));
    }
}
