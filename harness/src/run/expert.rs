//! `--policy expert`: the privileged scripted expert that runs inside each env worker
//! (`envs/python/libero_expert.py`). This side knows which tasks it has a plan for
//! (`tasks/expert.toml`) and how records name it.

use std::collections::BTreeMap;

use anyhow::{bail, Result};
use serde::Deserialize;
use sha2::{Digest, Sha256};

use crate::run::orchestrator::ExpertSettings;
use crate::protocol::Suite;

const COVERAGE_TOML: &str = include_str!("../../../tasks/expert.toml");

#[derive(Debug, Deserialize)]
struct Covered {
    tasks: Vec<usize>,
}

/// LIBERO benchmark -> task indices the expert has a plan for.
pub fn coverage() -> BTreeMap<String, Vec<usize>> {
    let file: BTreeMap<String, Covered> = toml::from_str(COVERAGE_TOML).expect("tasks/expert.toml is valid");
    file.into_iter().map(|(k, v)| (k, v.tasks)).collect()
}

/// Refuses, in one line, any planned task the expert has no plan for.
pub fn check_covered(suites: &[Suite], tasks: Option<&[usize]>) -> Result<()> {
    let cov = coverage();
    for suite in suites {
        let have = cov.get(&suite.benchmark).cloned().unwrap_or_default();
        let wanted: Vec<usize> = tasks.map(|t| t.to_vec()).unwrap_or_else(|| (0..suite.tasks).collect());
        let missing: Vec<String> = wanted.iter().filter(|t| !have.contains(t)).map(|t| t.to_string()).collect();
        if !missing.is_empty() {
            let list = if have.is_empty() { "none".to_string() } else { have.iter().map(|t| t.to_string()).collect::<Vec<_>>().join(",") };
            bail!(
                "the scripted expert has no plan for {} task(s) {}; it covers tasks {list} of {} (tasks/expert.toml): pass --tasks with those",
                suite.name,
                missing.join(","),
                suite.name
            );
        }
    }
    Ok(())
}

/// How records name the expert: its source hash (a changed plan is another policy) and settings.
pub fn policy_id(settings: &ExpertSettings) -> String {
    let hash = Sha256::digest(geopredict_envs::libero::EXPERT_SOURCE.as_bytes());
    let hex: String = hash.iter().take(6).map(|b| format!("{b:02x}")).collect();
    let mut id = format!("expert:{hex}");
    if settings.noise_std > 0.0 {
        id.push_str(&format!(":noise={}", settings.noise_std));
    }
    if settings.randomize {
        id.push_str(":randomize");
    }
    if settings.gain != 1.0 {
        id.push_str(&format!(":gain={}", settings.gain));
    }
    if settings.cone {
        id.push_str(":cone");
    }
    id
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::resolve_suites;

    #[test]
    fn uncovered_tasks_are_refused_by_name() {
        assert!(check_covered(&resolve_suites("libero-object").unwrap(), None).is_ok());
        let err = check_covered(&resolve_suites("libero-goal").unwrap(), Some(&[0])).unwrap_err().to_string();
        assert!(err.contains("no plan for libero-goal task(s) 0"), "{err}");
    }

    #[test]
    fn settings_change_the_policy_id() {
        let clean = policy_id(&ExpertSettings { noise_std: 0.0, randomize: false, gain: 1.0, cone: false });
        let noisy = policy_id(&ExpertSettings { noise_std: 0.1, randomize: true, gain: 1.0, cone: false });
        let soft = policy_id(&ExpertSettings { noise_std: 0.05, randomize: true, gain: 0.3, cone: false });
        let cone = policy_id(&ExpertSettings { noise_std: 0.05, randomize: false, gain: 0.3, cone: true });
        assert!(soft.ends_with(":noise=0.05:randomize:gain=0.3"), "{soft}");
        assert!(cone.ends_with(":noise=0.05:gain=0.3:cone"), "{cone}");
        assert!(clean.starts_with("expert:") && !clean.contains("noise"));
        assert!(noisy.ends_with(":noise=0.1:randomize"), "{noisy}");
    }
}
