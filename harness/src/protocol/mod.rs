//! What a run is, as data: evaluation protocols (`tasks/protocols/*.toml`) and the suite
//! catalog (`tasks/suites.toml`), the episode plan they expand to ([`plan`]), the task and
//! init-state selections ([`selection`]), and the observation → policy-input transform each
//! protocol defines ([`transform`]). A protocol fixes everything that changes a success rate;
//! its hash identifies the exact settings and is stamped on every record and table.
//!
//! A foundation room: it imports nothing else of the crate.

pub mod plan;
pub mod selection;
pub mod transform;

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use geopredict_envs::messages::FixturePose;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// RoboCasa's task registry and Human-50 protocol (the robocasa protocol hashes the whole file).
pub(crate) const REGISTRY_TOML: &str = include_str!("../../../tasks/robocasa.toml");

/// Built-in protocols, compiled in so the binary does not depend on the working directory.
const BUILTIN_PROTOCOLS: [(&str, &str); 4] = [
    ("openpi", include_str!("../../../tasks/protocols/openpi.toml")),
    ("openpi-fresh", include_str!("../../../tasks/protocols/openpi-fresh.toml")),
    ("lerobot", include_str!("../../../tasks/protocols/lerobot.toml")),
    ("libero-official", include_str!("../../../tasks/protocols/libero-official.toml")),
];
/// Fixture-placement tables (`fixture_poses` of a protocol): name, benchmark, table. Made by
/// `envs/python/tools/make_openpi_fixtures.py`; compiled in, and part of the protocol hash.
const BUILTIN_FIXTURES: [(&str, &str, &str); 4] = [
    ("openpi", "libero_spatial", include_str!("../../../tasks/fixtures/openpi/libero_spatial.json")),
    ("openpi", "libero_object", include_str!("../../../tasks/fixtures/openpi/libero_object.json")),
    ("openpi", "libero_goal", include_str!("../../../tasks/fixtures/openpi/libero_goal.json")),
    ("openpi", "libero_10", include_str!("../../../tasks/fixtures/openpi/libero_10.json")),
];
const SUITES_TOML: &str = include_str!("../../../tasks/suites.toml");

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SeedRule {
    /// Every episode uses `seed` (openpi seeds once per task; with our per-episode reset
    /// that is the same seed every time).
    Fixed,
    /// Episode at init state i uses `seed + i` (lerobot's sub-env seeding).
    PlusInitState,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SuccessRule {
    /// Success iff a policy step returns `done` (LIBERO's done is its goal predicate).
    Done,
}

/// How the raw OpenGL frame becomes the image the policy sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageTransform {
    /// The frame as rendered (bottom row first).
    None,
    /// `img[::-1, ::-1]` of the raw frame: upright, mirrored left-right (openpi, lerobot).
    Rotate180,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateLayout {
    /// 8-D: eef pos (3), axis-angle of eef quat (3), gripper qpos (2) — openpi / lerobot.
    EefPosAxisangleGripper,
    /// 9-D: joint positions (7), gripper qpos (2).
    JointPosGripper,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Protocol {
    pub name: String,
    pub description: String,
    pub wait_steps: u32,
    pub wait_action: Vec<f64>,
    pub replan_steps: usize,
    pub default_trials: usize,
    pub seed: u64,
    pub seed_rule: SeedRule,
    pub success: SuccessRule,
    pub render_size: usize,
    pub cameras: Vec<String>,
    pub hard_reset: bool,
    pub reset_sim_data: bool,
    pub fast_render: bool,
    pub image_transform: ImageTransform,
    pub policy_image_size: usize,
    pub state: StateLayout,
    /// robosuite camera name -> the policy's image key.
    pub policy_cameras: BTreeMap<String, String>,
    /// LIBERO benchmark name -> policy steps per episode (after the wait steps).
    pub max_steps: BTreeMap<String, usize>,
    /// Where the fixtures (bodies an init state does not set) stand in each episode: the name of
    /// a table of the poses a reference harness's episode sequence gives each init state
    /// (`tasks/fixtures/<name>/`). Absent: where this protocol's own reset puts them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fixture_poses: Option<String>,
    /// A task registry that fixes the rest of the episode (RoboCasa's scenes, robot, objects:
    /// `robocasa` is `tasks/robocasa.toml`); its text is part of the hash.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task_registry: Option<String>,
}

/// Fixture poses per task and init state, as `tasks/fixtures/<name>/<benchmark>.json` holds them.
#[derive(Debug, Clone, Deserialize)]
pub struct FixtureTable {
    pub name: String,
    pub benchmark: String,
    pub tasks: Vec<FixtureTask>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct FixtureTask {
    pub task_index: usize,
    pub task_name: String,
    /// Root body of each fixture.
    pub bodies: Vec<String>,
    /// `poses[k][j]`: body j in the episode at init state k (x y z, quaternion w x y z).
    pub poses: Vec<Vec<[f64; 7]>>,
}

impl FixtureTable {
    /// The fixtures of `task_index` at `init_state_index`.
    pub fn poses(&self, task_index: usize, init_state_index: usize) -> Result<Vec<FixturePose>> {
        let task = self.tasks.iter().find(|t| t.task_index == task_index).with_context(|| {
            format!("the {} fixture table of {} has no task {task_index}; regenerate tasks/fixtures/{} (envs/python/tools/make_openpi_fixtures.py)", self.name, self.benchmark, self.name)
        })?;
        let poses = task.poses.get(init_state_index).with_context(|| {
            format!(
                "init state {init_state_index} of {} task {task_index} has no {} fixture placement (the table covers init states 0-{}); \
                 regenerate tasks/fixtures/{} with --episodes {} or use another protocol",
                self.benchmark,
                self.name,
                task.poses.len().saturating_sub(1),
                self.name,
                init_state_index + 1
            )
        })?;
        Ok(task.bodies.iter().zip(poses).map(|(body, pose)| FixturePose { body: body.clone(), pose: *pose }).collect())
    }
}

impl Protocol {
    /// A built-in protocol by name, or a TOML file by path.
    pub fn load(name_or_path: &str) -> Result<Self> {
        if let Some((_, text)) = BUILTIN_PROTOCOLS.iter().find(|(n, _)| *n == name_or_path) {
            return Self::parse(text, name_or_path);
        }
        let path = Path::new(name_or_path);
        if name_or_path.ends_with(".toml") {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read protocol file {}", path.display()))?;
            return Self::parse(&text, name_or_path);
        }
        bail!("unknown protocol {name_or_path:?}; valid: {} (or a path to a .toml file)", builtin_names().join(", "))
    }

    fn parse(text: &str, origin: &str) -> Result<Self> {
        let p: Protocol = toml::from_str(text).with_context(|| format!("protocol {origin} is malformed"))?;
        p.validate().with_context(|| format!("protocol {origin} is invalid"))?;
        Ok(p)
    }

    fn validate(&self) -> Result<()> {
        if self.wait_action.len() != 7 {
            bail!("wait_action must have 7 values (LIBERO's action), has {}", self.wait_action.len());
        }
        if self.replan_steps == 0 {
            bail!("replan_steps must be at least 1");
        }
        for cam in &self.cameras {
            if !self.policy_cameras.contains_key(cam) {
                bail!("camera {cam} has no entry in policy_cameras");
            }
        }
        if let Some(name) = &self.fixture_poses {
            if !BUILTIN_FIXTURES.iter().any(|(n, _, _)| n == name) {
                let mut known: Vec<&str> = BUILTIN_FIXTURES.iter().map(|(n, _, _)| *n).collect();
                known.dedup();
                bail!("unknown fixture_poses table {name:?}; known: {}", known.join(", "));
            }
        }
        Ok(())
    }

    /// The fixture table of `benchmark` this protocol places fixtures by, if any.
    pub fn fixture_table(&self, benchmark: &str) -> Result<Option<FixtureTable>> {
        let Some(name) = &self.fixture_poses else { return Ok(None) };
        let (_, _, text) = BUILTIN_FIXTURES
            .iter()
            .find(|(n, b, _)| n == name && *b == benchmark)
            .with_context(|| format!("protocol {} places fixtures by the {name} table, which has none for {benchmark}", self.name))?;
        #[derive(Deserialize)]
        struct File {
            benchmark: String,
            tasks: Vec<FixtureTask>,
        }
        let file: File = serde_json::from_str(text).with_context(|| format!("tasks/fixtures/{name}/{benchmark}.json is malformed"))?;
        Ok(Some(FixtureTable { name: name.clone(), benchmark: file.benchmark, tasks: file.tasks }))
    }

    /// First 12 hex digits of SHA-256 over the canonical JSON of every setting. Comments and
    /// key order in the TOML do not change it; any value does.
    /// A fixture table's content counts as a setting.
    pub fn hash(&self) -> String {
        let mut h = Sha256::new();
        h.update(serde_json::to_vec(self).expect("protocol serialises"));
        for (_, _, text) in BUILTIN_FIXTURES.iter().filter(|(n, _, _)| Some(*n) == self.fixture_poses.as_deref()) {
            h.update(text.as_bytes());
        }
        if self.task_registry.as_deref() == Some("robocasa") {
            h.update(REGISTRY_TOML.as_bytes());
        }
        h.finalize().iter().take(6).map(|b| format!("{b:02x}")).collect()
    }

    pub fn max_steps(&self, benchmark: &str) -> Result<usize> {
        self.max_steps
            .get(benchmark)
            .copied()
            .with_context(|| format!("protocol {} has no max_steps for {benchmark}", self.name))
    }

    pub fn episode_seed(&self, init_state_index: usize) -> u64 {
        match self.seed_rule {
            SeedRule::Fixed => self.seed,
            SeedRule::PlusInitState => self.seed + init_state_index as u64,
        }
    }
}

pub fn builtin_names() -> Vec<&'static str> {
    BUILTIN_PROTOCOLS.iter().map(|(n, _)| *n).collect()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Suite {
    pub name: String,
    pub benchmark: String,
    pub tasks: usize,
    pub init_states: usize,
    /// A perturbed suite (LIBERO-PRO): the suite it perturbs, whose step limits every
    /// protocol applies to it, and the perturbation axis (LIBERO-PRO's own benchmark suffix).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub original: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axis: Option<String>,
    /// `"none"`: the suite's scenes have no fixtures (measured, docs/robustness.md), so a
    /// protocol that places fixtures by a table places none and needs no table for it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fixtures: Option<String>,
    /// `"bddl"`: prompt with the scene file's own `(:language ...)`, for the axes whose
    /// perturbation is the instruction (LIBERO-PRO's `_lan`, `_task`: their files keep the
    /// original names, from which LIBERO reads the task language openpi prompts with).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instruction: Option<String>,
    /// What the installed LIBERO package lacks for this suite (scene files, init states,
    /// meshes): such a suite is refused by name before anything starts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub missing: Option<String>,
}

impl Suite {
    /// The benchmark whose step limits the protocols give this suite: its original's, for a
    /// perturbed suite (LIBERO-PRO keeps the original task and its horizon).
    pub fn limits_benchmark(&self) -> Result<String> {
        match &self.original {
            None => Ok(self.benchmark.clone()),
            Some(o) => Ok(resolve_suites(o).with_context(|| format!("suite {} names original {o}", self.name))?[0].benchmark.clone()),
        }
    }

    /// Whether episodes are prompted with the scene file's own instruction.
    pub fn bddl_instruction(&self) -> bool {
        self.instruction.as_deref() == Some("bddl")
    }

    /// Whether a protocol's fixture table is needed for this suite's scenes.
    pub fn has_fixtures(&self) -> bool {
        self.fixtures.as_deref() != Some("none")
    }
}

#[derive(Debug, Clone, Deserialize)]
struct Group {
    name: String,
    members: Vec<String>,
}

#[derive(Debug, Clone, Deserialize)]
struct SuitesFile {
    suite: Vec<Suite>,
    group: Vec<Group>,
}

/// Resolves a suite or group name to its suites, in order.
pub fn resolve_suites(name: &str) -> Result<Vec<Suite>> {
    let file: SuitesFile = toml::from_str(SUITES_TOML).expect("tasks/suites.toml is valid");
    if let Some(s) = file.suite.iter().find(|s| s.name == name) {
        if let Some(missing) = &s.missing {
            bail!("suite {name} ({}) cannot run from the installed LIBERO package: {missing} (docs/robustness.md lists the suites that run)", s.benchmark);
        }
        return Ok(vec![s.clone()]);
    }
    if let Some(g) = file.group.iter().find(|g| g.name == name) {
        return Ok(g.members.iter().map(|m| file.suite.iter().find(|s| &s.name == m).expect("group member exists").clone()).collect());
    }
    let mut valid: Vec<&str> = file.suite.iter().filter(|s| s.missing.is_none()).map(|s| s.name.as_str()).collect();
    valid.extend(file.group.iter().map(|g| g.name.as_str()));
    valid.push("robocasa");
    bail!("unknown suite {name:?}; valid: {}", valid.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn openpi_protocol_has_the_published_constants() {
        let p = Protocol::load("openpi").unwrap();
        let steps: Vec<usize> = ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
            .iter()
            .map(|b| p.max_steps(b).unwrap())
            .collect();
        assert_eq!(steps, [220, 280, 300, 520]);
        assert_eq!(p.wait_steps, 10);
        assert_eq!(p.wait_action, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]);
        assert_eq!((p.replan_steps, p.default_trials, p.seed), (5, 50, 7));
        assert_eq!((p.render_size, p.policy_image_size), (256, 224));
        assert_eq!(p.image_transform, ImageTransform::Rotate180);
        assert!(!p.hard_reset);
    }

    #[test]
    fn every_builtin_protocol_loads_and_hashes_differently() {
        let hashes: Vec<String> = builtin_names().iter().map(|n| Protocol::load(n).unwrap().hash()).collect();
        assert_eq!(hashes.len(), 4);
        let distinct: std::collections::HashSet<&String> = hashes.iter().collect();
        assert_eq!(distinct.len(), 4, "{hashes:?}");
        assert!(hashes.iter().all(|h| h.len() == 12));
        assert_eq!(Protocol::load("lerobot").unwrap().max_steps("libero_spatial").unwrap(), 280);
    }

    #[test]
    fn hash_changes_with_any_value_and_not_with_comments() {
        let text = include_str!("../../../tasks/protocols/openpi.toml");
        let base = Protocol::parse(text, "t").unwrap().hash();
        let commented = Protocol::parse(&format!("# a comment\n{text}"), "t").unwrap().hash();
        assert_eq!(base, commented);
        let changed = Protocol::parse(&text.replace("replan_steps = 5", "replan_steps = 4"), "t").unwrap().hash();
        assert_ne!(base, changed);
    }

    #[test]
    fn unknown_protocol_lists_the_valid_ones() {
        let err = Protocol::load("openvla").unwrap_err().to_string();
        assert!(err.contains("openpi, openpi-fresh, lerobot, libero-official"), "{err}");
    }

    #[test]
    fn openpi_places_fixtures_by_its_table_and_openpi_fresh_does_not() {
        let openpi = Protocol::load("openpi").unwrap();
        for (benchmark, tasks) in [("libero_spatial", 10), ("libero_object", 10), ("libero_goal", 10), ("libero_10", 10)] {
            let table = openpi.fixture_table(benchmark).unwrap().unwrap();
            assert_eq!(table.tasks.len(), tasks, "{benchmark}");
            assert!(table.tasks.iter().all(|t| t.poses.len() == 50 && t.poses.iter().all(|p| p.len() == t.bodies.len())), "{benchmark}");
        }
        // Measured (../shared/docs/protocols.md): on libero_spatial task 0 the wooden cabinet
        // stands about 1 cm elsewhere in openpi's second episode; libero_object moves nothing.
        let spatial = openpi.fixture_table("libero_spatial").unwrap().unwrap();
        let t0 = &spatial.tasks[0];
        assert_eq!(t0.bodies, ["wooden_cabinet_1_main", "flat_stove_1_main"]);
        let moved = (0..3).map(|i| (t0.poses[1][0][i] - t0.poses[0][0][i]).powi(2)).sum::<f64>().sqrt();
        assert!((0.005..0.02).contains(&moved), "cabinet moved {moved} m");
        let object = openpi.fixture_table("libero_object").unwrap().unwrap();
        assert!(object.tasks.iter().all(|t| t.poses.iter().all(|p| p == &t.poses[0])));

        let poses = spatial.poses(0, 1).unwrap();
        assert_eq!((poses[0].body.as_str(), poses[0].pose), ("wooden_cabinet_1_main", t0.poses[1][0]));
        let err = spatial.poses(0, 50).unwrap_err().to_string();
        assert!(err.contains("init state 50") && err.contains("covers init states 0-49") && err.contains("--episodes 51"), "{err}");

        let fresh = Protocol::load("openpi-fresh").unwrap();
        assert!(fresh.fixture_table("libero_spatial").unwrap().is_none());
        // Apart from its name and the table, openpi-fresh is openpi.
        let renamed = Protocol { name: openpi.name.clone(), description: openpi.description.clone(), fixture_poses: Some("openpi".into()), ..fresh.clone() };
        assert_eq!(renamed, openpi);
    }

    #[test]
    fn fixture_tables_parse_to_the_exact_floats_python_wrote() {
        // serde_json without `float_roundtrip` reads e.g. 0.9996222395588725 as ...724: the
        // poses must be the nearest f64 of their text, as Python and Rust's `str::parse` read it.
        let openpi = Protocol::load("openpi").unwrap();
        for (_, benchmark, text) in BUILTIN_FIXTURES {
            let table = openpi.fixture_table(benchmark).unwrap().unwrap();
            let mut rest: &str = text;
            for task in &table.tasks {
                let start = rest.find("\"poses\":").expect("a poses key per task") + 8;
                let end = start + rest[start..].find('}').unwrap();
                let exact: Vec<f64> = rest[start..end].split(|c: char| !(c.is_ascii_digit() || "-+.eE".contains(c))).filter(|t| !t.is_empty()).map(|t| t.parse().unwrap()).collect();
                let parsed: Vec<f64> = task.poses.iter().flatten().flatten().copied().collect();
                assert_eq!(parsed, exact, "{benchmark} task {}", task.task_index);
                rest = &rest[end..];
            }
        }
    }

    #[test]
    fn unknown_fixture_tables_are_refused() {
        let text = include_str!("../../../tasks/protocols/openpi.toml").replace("fixture_poses = \"openpi\"", "fixture_poses = \"lerobot\"");
        let err = format!("{:#}", Protocol::parse(&text, "t").unwrap_err());
        assert!(err.contains("unknown fixture_poses table \"lerobot\"; known: openpi"), "{err}");
    }

    #[test]
    fn unknown_protocol_keys_are_refused() {
        let typo = include_str!("../../../tasks/protocols/openpi.toml").replace("wait_steps = 10", "wait_step = 10");
        let err = format!("{:#}", Protocol::parse(&typo, "t").unwrap_err());
        assert!(err.contains("wait_step"), "{err}");
    }

    #[test]
    fn lerobot_seeds_by_init_state() {
        let p = Protocol::load("lerobot").unwrap();
        assert_eq!(p.episode_seed(3), 1003);
        assert_eq!(Protocol::load("openpi").unwrap().episode_seed(3), 7);
    }

    #[test]
    fn suites_and_groups_resolve() {
        let long = resolve_suites("libero-long").unwrap();
        assert_eq!(long[0].benchmark, "libero_10");
        let all: Vec<String> = resolve_suites("libero").unwrap().into_iter().map(|s| s.benchmark).collect();
        assert_eq!(all, ["libero_spatial", "libero_object", "libero_goal", "libero_10"]);
        let err = resolve_suites("libero-90").unwrap_err().to_string();
        assert!(err.contains("libero-spatial") && err.contains("libero-long") && err.contains("libero"), "{err}");
    }

    #[test]
    fn perturbed_suites_name_their_original_and_axis_and_refuse_what_cannot_run() {
        let file: SuitesFile = toml::from_str(SUITES_TOML).unwrap();
        for s in &file.suite {
            assert!(s.fixtures.is_none() || s.fixtures.as_deref() == Some("none"), "{}: fixtures is \"none\" or absent", s.name);
            assert!(s.instruction.is_none() || s.instruction.as_deref() == Some("bddl"), "{}: instruction is \"bddl\" or absent", s.name);
            assert_eq!(s.original.is_some(), s.axis.is_some(), "{}: a perturbed suite names both", s.name);
            if s.original.is_some() {
                let original = &resolve_suites(s.original.as_ref().unwrap()).unwrap()[0];
                assert!(original.original.is_none(), "{}: perturbs an original suite", s.name);
                assert!(s.benchmark.starts_with(&original.benchmark), "{}: LIBERO-PRO names it after {}", s.name, original.benchmark);
            }
        }
        for g in &file.group {
            for m in &g.members {
                assert!(resolve_suites(m).is_ok(), "group {} has a member that cannot run: {m}", g.name);
            }
        }
        let swap = &resolve_suites("libero-object-swap").unwrap()[0];
        assert_eq!((swap.benchmark.as_str(), swap.axis.as_deref(), swap.limits_benchmark().unwrap().as_str()), ("libero_object_swap", Some("swap"), "libero_object"));
        assert!(!swap.has_fixtures() && resolve_suites("libero-object").unwrap()[0].has_fixtures());
        let err = resolve_suites("libero-object-with-red-stick").unwrap_err().to_string();
        assert!(err.contains("red_sticker.xml") && err.contains("docs/robustness.md"), "{err}");
        let err = resolve_suites("libero-object-env").unwrap_err().to_string();
        assert!(err.contains("without its scene files"), "{err}");
        let err = resolve_suites("libero-100").unwrap_err().to_string();
        assert!(err.contains("libero-object-swap") && !err.contains("libero-object-env"), "lists the runnable suites only: {err}");
        assert_eq!(resolve_suites("libero-object-pro").unwrap().len(), 6);
    }

}
