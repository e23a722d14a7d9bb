//! Evaluation protocols as data (`tasks/protocols/*.toml`) and the suite catalog
//! (`tasks/suites.toml`). A protocol fixes everything that changes a success rate; its hash
//! identifies the exact settings and is stamped on every record and table.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// Built-in protocols, compiled in so the binary does not depend on the working directory.
const BUILTIN_PROTOCOLS: [(&str, &str); 3] = [
    ("openpi", include_str!("../../tasks/protocols/openpi.toml")),
    ("lerobot", include_str!("../../tasks/protocols/lerobot.toml")),
    ("libero-official", include_str!("../../tasks/protocols/libero-official.toml")),
];
const SUITES_TOML: &str = include_str!("../../tasks/suites.toml");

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
        Ok(())
    }

    /// First 12 hex digits of SHA-256 over the canonical JSON of every setting. Comments and
    /// key order in the TOML do not change it; any value does.
    pub fn hash(&self) -> String {
        let json = serde_json::to_vec(self).expect("protocol serialises");
        let digest = Sha256::digest(&json);
        digest.iter().take(6).map(|b| format!("{b:02x}")).collect()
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
        return Ok(vec![s.clone()]);
    }
    if let Some(g) = file.group.iter().find(|g| g.name == name) {
        return Ok(g.members.iter().map(|m| file.suite.iter().find(|s| &s.name == m).expect("group member exists").clone()).collect());
    }
    let mut valid: Vec<&str> = file.suite.iter().map(|s| s.name.as_str()).collect();
    valid.extend(file.group.iter().map(|g| g.name.as_str()));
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
        assert_eq!(hashes.len(), 3);
        assert!(hashes[0] != hashes[1] && hashes[1] != hashes[2] && hashes[0] != hashes[2]);
        assert!(hashes.iter().all(|h| h.len() == 12));
        assert_eq!(Protocol::load("lerobot").unwrap().max_steps("libero_spatial").unwrap(), 280);
    }

    #[test]
    fn hash_changes_with_any_value_and_not_with_comments() {
        let text = include_str!("../../tasks/protocols/openpi.toml");
        let base = Protocol::parse(text, "t").unwrap().hash();
        let commented = Protocol::parse(&format!("# a comment\n{text}"), "t").unwrap().hash();
        assert_eq!(base, commented);
        let changed = Protocol::parse(&text.replace("replan_steps = 5", "replan_steps = 4"), "t").unwrap().hash();
        assert_ne!(base, changed);
    }

    #[test]
    fn unknown_protocol_lists_the_valid_ones() {
        let err = Protocol::load("openvla").unwrap_err().to_string();
        assert!(err.contains("openpi, lerobot, libero-official"), "{err}");
    }

    #[test]
    fn unknown_protocol_keys_are_refused() {
        let typo = include_str!("../../tasks/protocols/openpi.toml").replace("wait_steps = 10", "wait_step = 10");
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
}
