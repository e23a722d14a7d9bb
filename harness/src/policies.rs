//! The in-process policies a run, `serve` or `replay` names by flag (`zero`, `zero-predicting`,
//! `pi0`, `geopredict` from a checkpoint folder), the checkpoint's content hash, and what a
//! checkpoint says it was trained on.

use std::path::Path;

use anyhow::{bail, Context, Result};
use geopredict_policy::{Pi0Policy, Policy, ZeroPolicy};

use crate::results::stamp::files_hash;

/// Chunk length the zero policy returns (pi0's action horizon).
const ZERO_POLICY_HORIZON: usize = 50;

/// Refuses a `--noise-scale` that is negative or not finite (runs and `serve` alike).
pub fn check_noise_scale(scale: f32) -> Result<()> {
    if !(scale.is_finite() && scale >= 0.0) {
        bail!("--noise-scale must be a finite number >= 0 (1 is pi0's sampler, 0 deterministic); got {scale}");
    }
    Ok(())
}

/// An in-process policy: `zero`, `zero-predicting`, or a `pi0` / `geopredict` checkpoint.
pub fn load_policy(
    name: &str,
    checkpoint: Option<&Path>,
    tokenizer: Option<&Path>,
    no_normalize: bool,
    predicted_depth: bool,
    noise_scale: f32,
) -> Result<Box<dyn Policy>> {
    match name {
        "zero" => Ok(Box::new(ZeroPolicy::new(ZERO_POLICY_HORIZON))),
        "zero-predicting" => Ok(Box::new(ZeroPolicy::predicting(ZERO_POLICY_HORIZON))),
        name @ ("pi0" | "geopredict") => {
            let dir = checkpoint.with_context(|| format!("--policy {name} needs --checkpoint DIR"))?;
            let mut policy = Pi0Policy::load_with_tokenizer(dir, tokenizer).with_context(|| format!("loading the {name} checkpoint {}", dir.display()))?;
            if policy.tokenizer.is_none() {
                bail!(
                    "{} has no tokenizer.model or paligemma_tokenizer.model; pass --tokenizer FILE (PaliGemma's SentencePiece model)",
                    dir.display()
                );
            }
            match (name, policy.model.geo.is_some()) {
                ("geopredict", false) => bail!(
                    "{}/config.json has no `geopredict` section: it is a pi0 checkpoint; use --policy pi0, or make a GeoPredict one with `geopredict-eval policy init-geopredict`",
                    dir.display()
                ),
                ("pi0", true) => bail!("{} is a GeoPredict checkpoint (config.json has a `geopredict` section); use --policy geopredict", dir.display()),
                _ => {}
            }
            match (policy.norm_stats.is_some(), no_normalize) {
                (false, false) => bail!(
                    "{} ({} layout) has no norm stats: the policy's actions would come out unnormalised; add the stats it was trained with (norm_stats.json in openpi's format; lerobot's normalizer files; openpi's assets/<id>/norm_stats.json), or pass --no-normalize for test weights",
                    dir.display(),
                    policy.layout.name()
                ),
                (true, true) => bail!("{} has norm stats: drop --no-normalize", dir.display()),
                _ => {}
            }
            policy.predict_depth = predicted_depth;
            policy.noise_scale = noise_scale;
            Ok(Box::new(policy))
        }
        other => bail!("unknown policy {other}; valid: zero, zero-predicting, pi0, geopredict"),
    }
}

/// The checkpoint's identity: its config, weights, norm stats and tokenizer (`--tokenizer`
/// too), whatever path they sit at. Training state and notes are not part of it.
pub fn checkpoint_hash(checkpoint: Option<&Path>, tokenizer: Option<&Path>) -> Result<Option<String>> {
    let Some(dir) = checkpoint else { return Ok(None) };
    let ckpt = geopredict_policy::io::layout::open(dir)?;
    let mut files: Vec<std::path::PathBuf> = ckpt.weight_files.iter().chain(&ckpt.identity_files).cloned().collect();
    files.extend(geopredict_policy::io::tokenizer::TOKENIZER_FILES.iter().map(|n| dir.join(n)).filter(|p| p.exists()));
    files.sort();
    files.dedup();
    files.extend(tokenizer.map(Path::to_path_buf));
    Ok(Some(files_hash(&files)?))
}

/// What a checkpoint `geopredict-eval train` wrote was trained on, from its train.json:
/// "libero-object task 0 (120 episodes, init states 0-39)". `None` for a checkpoint
/// without one (imported, or a golden test set).
pub fn trained_on(checkpoint: &Path) -> Option<String> {
    let text = std::fs::read_to_string(checkpoint.join("train.json")).ok()?;
    let record: serde_json::Value = serde_json::from_str(&text).ok()?;
    let episodes = record.get("episodes")?.as_array()?;
    // Episode keys end in `<suite>_task<TT>_init<II>` (recorded) or `_demo<NN>` (imported).
    let mut tasks: std::collections::BTreeMap<String, std::collections::BTreeSet<usize>> = Default::default();
    for key in episodes.iter().filter_map(|e| e.as_str()) {
        let name = key.rsplit('/').next().unwrap_or(key);
        let (suite, rest) = name.rsplit_once("_task")?;
        let task: usize = rest.split('_').next()?.parse().ok()?;
        tasks.entry(suite.to_string()).or_default().insert(task);
    }
    let parts: Vec<String> = tasks
        .iter()
        .map(|(suite, t)| {
            format!("{suite} task{} {}", if t.len() > 1 { "s" } else { "" }, spans(t))
        })
        .collect();
    let init = record.get("init_states").and_then(|v| v.as_str()).unwrap_or("?");
    Some(format!("{} ({} episodes, init states {init})", parts.join("; "), episodes.len()))
}

/// Sorted indices as runs, the way `--tasks` takes them: {0, 1, 2, 5} -> "0-2, 5".
fn spans(indices: &std::collections::BTreeSet<usize>) -> String {
    let mut runs: Vec<(usize, usize)> = Vec::new();
    for &i in indices {
        match runs.last_mut() {
            Some((_, end)) if *end + 1 == i => *end = i,
            _ => runs.push((i, i)),
        }
    }
    let runs: Vec<String> = runs.iter().map(|&(a, b)| if a == b { a.to_string() } else { format!("{a}-{b}") }).collect();
    runs.join(", ")
}

#[cfg(test)]
mod tests {
    #[test]
    fn trained_on_names_task_runs_as_tasks_takes_them() {
        let set = |v: &[usize]| v.iter().copied().collect();
        assert_eq!(super::spans(&set(&[0, 1, 2, 3, 4, 5, 6, 7, 8, 9])), "0-9");
        assert_eq!(super::spans(&set(&[0, 1, 2, 5, 7, 8])), "0-2, 5, 7-8");
        assert_eq!(super::spans(&set(&[4])), "4");
    }
}
