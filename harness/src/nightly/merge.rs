//! `geopredict-eval merge OUT DIR...`: one run folder from several (the shards of one plan,
//! or runs of one evaluation on different machines), with the tables of a single-machine run.
//!
//! Merging refuses what must not share a table: another protocol, policy or checkpoint
//! content, Python stack or package versions, init-states file, or shards of different plans.
//! An episode found twice is kept once; two different outcomes of one episode are refused.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use crate::results::records::{self, read_records, read_run_info, EpisodeRecord, FailureKind, RunDir, RunInfo};
use crate::results::records::{EpisodeKey, MergedSource};
use crate::results::summary::Summary;

#[derive(Debug, clap::Args)]
pub struct MergeArgs {
    /// The merged run folder (must not exist yet, or be empty: merge never overwrites).
    pub out: PathBuf,
    /// Run folders to merge (the shards of one plan, in any order).
    #[arg(required = true, num_args = 1..)]
    pub dirs: Vec<PathBuf>,
    /// Write the merge even when shards or episodes of the plan are missing (the tables then
    /// cover only what ran; run.json lists what is missing).
    #[arg(long)]
    pub allow_partial: bool,
}

struct Input {
    dir: PathBuf,
    info: RunInfo,
    records: Vec<EpisodeRecord>,
}

/// The policy as merge compares it: the policy kind and the checkpoint's content hash (the
/// checkpoint's path differs between machines); the whole id when there is no checkpoint.
fn policy_identity(info: &RunInfo) -> String {
    match &info.checkpoint_hash {
        Some(h) => format!("{} checkpoint {h}", info.policy.split(':').next().unwrap_or("")),
        None => info.policy.clone(),
    }
}

fn check_compatible(first: &Input, other: &Input) -> Result<()> {
    let (a, b) = (&first.info, &other.info);
    let (da, db) = (first.dir.display(), other.dir.display());
    let mismatch = |what: &str, x: &str, y: &str| -> Result<()> {
        if x != y {
            bail!("{da} and {db} were run with different {what} ({x} vs {y}): their episodes cannot share a table; merge only runs of one evaluation");
        }
        Ok(())
    };
    mismatch("protocols", &format!("{} {}", a.protocol, a.protocol_hash), &format!("{} {}", b.protocol, b.protocol_hash))?;
    mismatch("policies", &policy_identity(a), &policy_identity(b))?;
    mismatch("Python stacks", &a.python_stack, &b.python_stack)?;
    let none = || "none".to_string();
    mismatch("init-states files", &a.init_states_hash.clone().unwrap_or_else(none), &b.init_states_hash.clone().unwrap_or_else(none))?;
    if !a.packages.is_empty() && !b.packages.is_empty() && a.packages != b.packages {
        let keys: BTreeSet<&String> = a.packages.keys().chain(b.packages.keys()).collect();
        let diff: Vec<String> = keys
            .into_iter()
            .filter(|k| a.packages.get(*k) != b.packages.get(*k))
            .map(|k| format!("{k} {} vs {}", a.packages.get(k).map_or("none", String::as_str), b.packages.get(k).map_or("none", String::as_str)))
            .collect();
        bail!("{da} and {db} ran different package versions ({}): their episodes cannot share a table; merge only runs of one stack", diff.join(", "));
    }
    match (&a.shard, &b.shard) {
        (Some(x), Some(y)) if (x.count, &x.plan_sha) != (y.count, &y.plan_sha) => bail!(
            "{da} is shard {}/{} of plan {} but {db} is shard {}/{} of plan {}: shards of different plans (other suites, tasks, trials or shard counts) do not merge",
            x.index, x.count, x.plan_sha, y.index, y.count, y.plan_sha
        ),
        (Some(_), None) | (None, Some(_)) => bail!("{} is a shard but {} is not: merge shards of one plan, or whole runs", if a.shard.is_some() { &da } else { &db }, if a.shard.is_some() { &db } else { &da }),
        _ => Ok(()),
    }
}

/// Whether two records of one episode tell the same outcome (times and retries aside).
fn same_outcome(a: &EpisodeRecord, b: &EpisodeRecord) -> bool {
    (a.success, a.steps, a.failure_kind, a.final_eef_pos) == (b.success, b.steps, b.failure_kind, b.final_eef_pos)
}

#[derive(Debug)]
pub struct Merged {
    pub summary: Summary,
    pub episodes: usize,
    /// Planned episodes of the merged shards without a record (a partial merge).
    pub missing: Vec<EpisodeKey>,
    /// Shards of the plan not given (a partial merge), as `i/n`.
    pub missing_shards: Vec<String>,
}

/// The folders' Rerun recordings and videos, hard-linked (copied across filesystems) into the
/// merged folder, so its failures can be opened from it. Names are per episode, so a name
/// already there is the same episode and is skipped.
fn bring_media(from: &Path, out: &Path) -> Result<()> {
    for sub in ["recordings", "videos"] {
        let Ok(entries) = std::fs::read_dir(from.join(sub)) else { continue };
        std::fs::create_dir_all(out.join(sub))?;
        for entry in entries.flatten() {
            let dest = out.join(sub).join(entry.file_name());
            if dest.exists() || !entry.path().is_file() {
                continue;
            }
            if std::fs::hard_link(entry.path(), &dest).is_err() {
                std::fs::copy(entry.path(), &dest).with_context(|| format!("copying {} into {}", entry.path().display(), out.display()))?;
            }
        }
    }
    Ok(())
}

pub fn run(args: &MergeArgs) -> Result<Merged> {
    let out = &args.out;
    if out.exists() && std::fs::read_dir(out).map(|mut d| d.next().is_some()).unwrap_or(true) {
        bail!("{} already exists and is not empty: merge never overwrites; choose a new OUT folder", out.display());
    }
    let mut inputs = Vec::new();
    let mut seen_dirs = BTreeSet::new();
    for dir in &args.dirs {
        let canonical = std::fs::canonicalize(dir).with_context(|| format!("{} does not exist", dir.display()))?;
        if !seen_dirs.insert(canonical.clone()) {
            bail!("{} is given twice", dir.display());
        }
        if canonical == std::fs::canonicalize(out).unwrap_or_default() {
            bail!("OUT {} is also an input; choose a new OUT folder", out.display());
        }
        let info = read_run_info(dir)?.with_context(|| format!("{} has no run.json: not a geopredict-eval run folder", dir.display()))?;
        if dir.join(crate::dataset::DATASET_FILE).exists() {
            bail!("{} is a dataset (`record` output): datasets are not merged; pass each folder to `train --data` instead", dir.display());
        }
        records::check_not_being_written(dir)?;
        let records = read_records(dir)?;
        inputs.push(Input { dir: dir.clone(), info, records });
    }
    for other in &inputs[1..] {
        check_compatible(&inputs[0], other)?;
    }
    if inputs.iter().map(|i| &i.info.git_revision).collect::<BTreeSet<_>>().len() > 1 {
        let revs: Vec<String> = inputs.iter().map(|i| format!("{} at {}", i.dir.display(), i.info.git_revision)).collect();
        eprintln!("warning: the folders were made by different harness revisions ({}); the protocol hashes agree", revs.join(", "));
    }

    // Shards: each index once; the whole plan's episode order for the merged file (shard
    // order, also for a partial merge).
    inputs.sort_by_key(|i| i.info.shard.as_ref().map(|s| s.index));
    let mut plan_order: Option<Vec<EpisodeKey>> = None;
    let mut missing_shards: Vec<String> = Vec::new();
    if let Some(first) = &inputs[0].info.shard {
        let mut by_index: BTreeMap<usize, &Input> = BTreeMap::new();
        for input in &inputs {
            let s = input.info.shard.as_ref().expect("checked: all are shards");
            if let Some(prev) = by_index.insert(s.index, input) {
                bail!("{} and {} are both shard {}/{}: merge each shard once", prev.dir.display(), input.dir.display(), s.index, s.count);
            }
        }
        missing_shards = (1..=first.count).filter(|i| !by_index.contains_key(i)).map(|i| format!("{i}/{}", first.count)).collect();
        if !missing_shards.is_empty() && !args.allow_partial {
            bail!("shard {} of plan {} is missing: run it (--shard) and merge again, or pass --allow-partial", missing_shards.join(", "), first.plan_sha);
        }
        if missing_shards.is_empty() {
            let keys: Vec<EpisodeKey> = by_index.values().flat_map(|i| i.info.shard.as_ref().unwrap().keys.clone()).collect();
            if crate::run::shard::keys_sha(&keys) != first.plan_sha {
                bail!("the shards' episode lists do not add up to plan {} (a shard folder was edited?); rerun the shards", first.plan_sha);
            }
            plan_order = Some(keys);
        }
    }

    // One record per episode: a real outcome wins over an infra failure; two different real
    // outcomes of one episode mean two different evaluations.
    let mut chosen: BTreeMap<EpisodeKey, (EpisodeRecord, &Path)> = BTreeMap::new();
    let mut first_seen: Vec<EpisodeKey> = Vec::new();
    for input in &inputs {
        for r in &input.records {
            let key = r.key();
            match chosen.get(&key) {
                None => {
                    first_seen.push(key.clone());
                    chosen.insert(key, (r.clone(), &input.dir));
                }
                Some((kept, from)) => {
                    let infra = |x: &EpisodeRecord| x.failure_kind == Some(FailureKind::Infra);
                    if infra(kept) && !infra(r) {
                        chosen.insert(key, (r.clone(), &input.dir));
                    } else if !infra(kept) && !infra(r) && !same_outcome(kept, r) {
                        bail!(
                            "episode {} task {} init state {} has different outcomes in {} and {} (success {} vs {}, {} vs {} steps): not the same evaluation; merge one of them",
                            key.0, key.1, key.2, from.display(), input.dir.display(), kept.success, r.success, kept.steps, r.steps
                        );
                    }
                }
            }
        }
    }

    // What each folder planned and did not record.
    let mut missing = Vec::new();
    let mut sources = Vec::new();
    for input in &inputs {
        let mut source_missing = 0;
        if let Some(s) = &input.info.shard {
            for k in &s.keys {
                if !chosen.contains_key(k) {
                    missing.push(k.clone());
                    source_missing += 1;
                }
            }
        }
        sources.push(MergedSource {
            dir: std::fs::canonicalize(&input.dir).unwrap_or_else(|_| input.dir.clone()).display().to_string(),
            shard: input.info.shard.as_ref().map(|s| format!("{}/{}", s.index, s.count)),
            git_revision: input.info.git_revision.clone(),
            created: input.info.created.clone(),
            episodes: input.records.len(),
            missing: source_missing,
        });
    }
    if !missing.is_empty() && !args.allow_partial {
        let shown: Vec<String> = missing.iter().take(3).map(|(b, t, i)| format!("{b} task {t} init {i}")).collect();
        bail!(
            "{} planned episodes have no record (first: {}): resume those shards with their own commands, or pass --allow-partial",
            missing.len(),
            shown.join(", ")
        );
    }

    let order = plan_order.unwrap_or(first_seen);
    let mut info = inputs[0].info.clone();
    info.shard = None;
    info.merged_from = sources;
    info.missing_shards = missing_shards.clone();
    info.created = crate::results::stamp::utc_iso(crate::results::stamp::unix_now());
    info.command = std::env::args().collect();
    if info.packages.is_empty() {
        info.packages = inputs.iter().map(|i| i.info.packages.clone()).find(|p| !p.is_empty()).unwrap_or_default();
    }
    let mut run_dir = RunDir::open(out, &info)?;
    let mut written = 0;
    for key in &order {
        if let Some((rec, _)) = chosen.get(key) {
            run_dir.append(rec)?;
            written += 1;
        }
    }
    drop(run_dir);
    for input in &inputs {
        bring_media(&input.dir, out)?;
    }
    let summary = crate::results::summary::write_summary(out)?;
    Ok(Merged { summary, episodes: written, missing, missing_shards })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::results::records::tests::{info, record};
    use crate::results::records::ShardInfo;

    fn folder(root: &Path, name: &str, info: &RunInfo, recs: &[EpisodeRecord]) -> PathBuf {
        let dir = root.join(name);
        let mut run = RunDir::open(&dir, info).unwrap();
        for r in recs {
            run.append(r).unwrap();
        }
        dir
    }

    fn shard(index: usize, keys: &[(usize, usize)], all: &[(usize, usize)]) -> ShardInfo {
        let k = |v: &[(usize, usize)]| v.iter().map(|&(t, i)| ("libero_object".to_string(), t, i)).collect::<Vec<_>>();
        ShardInfo { index, count: 2, plan_episodes: all.len(), plan_sha: crate::run::shard::keys_sha(&k(all)), keys: k(keys) }
    }

    fn args(out: &Path, dirs: &[&PathBuf], allow_partial: bool) -> MergeArgs {
        MergeArgs { out: out.to_path_buf(), dirs: dirs.iter().map(|d| d.to_path_buf()).collect(), allow_partial }
    }

    #[test]
    fn shards_merge_in_plan_order_and_partial_needs_asking() {
        let tmp = tempfile::tempdir().unwrap();
        let all = [(0, 0), (0, 1), (1, 0)];
        let mut a = info("abc", "zero");
        a.shard = Some(shard(1, &all[..2], &all));
        let mut b = info("abc", "zero");
        b.shard = Some(shard(2, &all[2..], &all));
        let s1 = folder(tmp.path(), "s1", &a, &[record(0, 1, false), record(0, 0, true)]);
        let s2 = folder(tmp.path(), "s2", &b, &[record(1, 0, true)]);
        std::fs::create_dir_all(s1.join("recordings")).unwrap();
        std::fs::write(s1.join("recordings/libero-object_task00_init01.rrd"), b"rrd").unwrap();

        // Shard 2 alone: refused, naming the missing shard; with --allow-partial it merges.
        let out = tmp.path().join("partial");
        let err = run(&args(&out, &[&s2], false)).unwrap_err().to_string();
        assert!(err.contains("shard 1/2") && err.contains("--allow-partial"), "{err}");
        assert!(!out.exists());
        assert_eq!(run(&args(&out, &[&s2], true)).unwrap().episodes, 1);

        // Both, in either order: the plan's order, the tables of all three episodes.
        let out = tmp.path().join("merged");
        let m = run(&args(&out, &[&s2, &s1], false)).unwrap();
        let keys: Vec<(usize, usize)> = read_records(&out).unwrap().iter().map(|r| (r.task_index, r.init_state_index)).collect();
        assert_eq!(keys, all);
        assert_eq!((m.summary.overall.successes, m.summary.overall.trials), (2, 3));
        let merged = read_run_info(&out).unwrap().unwrap();
        assert!(merged.shard.is_none() && merged.merged_from.len() == 2);
        assert_eq!(std::fs::read(out.join("recordings/libero-object_task00_init01.rrd")).unwrap(), b"rrd", "recordings come along");

        // Nothing overwritten: an existing OUT is refused.
        let err = run(&args(&out, &[&s1, &s2], false)).unwrap_err().to_string();
        assert!(err.contains("never overwrites"), "{err}");
    }

    #[test]
    fn a_shard_with_unrecorded_episodes_is_partial() {
        let tmp = tempfile::tempdir().unwrap();
        let all = [(0, 0), (0, 1), (1, 0)];
        let mut a = info("abc", "zero");
        a.shard = Some(shard(1, &all[..2], &all));
        let mut b = info("abc", "zero");
        b.shard = Some(shard(2, &all[2..], &all));
        let s1 = folder(tmp.path(), "s1", &a, &[record(0, 0, true)]);
        let s2 = folder(tmp.path(), "s2", &b, &[record(1, 0, true)]);
        let err = run(&args(&tmp.path().join("m"), &[&s1, &s2], false)).unwrap_err().to_string();
        assert!(err.contains("1 planned episodes have no record") && err.contains("task 0 init 1"), "{err}");
        let m = run(&args(&tmp.path().join("m2"), &[&s1, &s2], true)).unwrap();
        assert_eq!(m.missing, vec![("libero_object".to_string(), 0, 1)]);
    }

    #[test]
    fn mixed_runs_are_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let base = folder(tmp.path(), "base", &info("abc", "zero"), &[record(0, 0, true)]);
        let other_protocol = folder(tmp.path(), "proto", &info("def", "zero"), &[]);
        let err = run(&args(&tmp.path().join("m1"), &[&base, &other_protocol], false)).unwrap_err().to_string();
        assert!(err.contains("different protocols"), "{err}");
        let mut ckpt = info("abc", "pi0:/a/ckpt");
        ckpt.checkpoint_hash = Some("111".into());
        let mut moved = info("abc", "pi0:/b/elsewhere");
        moved.checkpoint_hash = Some("111".into());
        let mut retrained = info("abc", "pi0:/a/ckpt");
        retrained.checkpoint_hash = Some("222".into());
        let (c1, c2, c3) = (folder(tmp.path(), "c1", &ckpt, &[]), folder(tmp.path(), "c2", &moved, &[]), folder(tmp.path(), "c3", &retrained, &[]));
        // The same checkpoint content at another path merges; other content does not.
        run(&args(&tmp.path().join("m2"), &[&c1, &c2], false)).unwrap();
        let err = run(&args(&tmp.path().join("m3"), &[&c1, &c3], false)).unwrap_err().to_string();
        assert!(err.contains("different policies"), "{err}");
        // A shard beside a whole run.
        let mut s = info("abc", "zero");
        s.shard = Some(shard(1, &[(0, 0)], &[(0, 0), (0, 1)]));
        let sh = folder(tmp.path(), "sh", &s, &[]);
        let err = run(&args(&tmp.path().join("m4"), &[&base, &sh], false)).unwrap_err().to_string();
        assert!(err.contains("is a shard but"), "{err}");
        // Another mujoco.
        let (mut old, mut new) = (info("abc", "zero"), info("abc", "zero"));
        old.packages.insert("mujoco".into(), "2.3.7".into());
        new.packages.insert("mujoco".into(), "3.4.0".into());
        let (p1, p2) = (folder(tmp.path(), "p1", &old, &[]), folder(tmp.path(), "p2", &new, &[]));
        let err = run(&args(&tmp.path().join("m5"), &[&p1, &p2], false)).unwrap_err().to_string();
        assert!(err.contains("mujoco 2.3.7 vs 3.4.0"), "{err}");
        for m in ["m1", "m3", "m4", "m5"] {
            assert!(!tmp.path().join(m).exists(), "{m} written");
        }
    }

    #[test]
    fn duplicates_are_kept_once_and_conflicts_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let mut infra = record(0, 1, false);
        infra.failure_kind = Some(FailureKind::Infra);
        let a = folder(tmp.path(), "a", &info("abc", "zero"), &[record(0, 0, true), infra]);
        let b = folder(tmp.path(), "b", &info("abc", "zero"), &[record(0, 0, true), record(0, 1, false)]);
        let m = run(&args(&tmp.path().join("m"), &[&a, &b], false)).unwrap();
        assert_eq!(m.episodes, 2);
        let recs = read_records(&tmp.path().join("m")).unwrap();
        assert_eq!(recs[1].failure_kind, Some(FailureKind::Policy), "the real outcome replaces the infra failure");
        let c = folder(tmp.path(), "c", &info("abc", "zero"), &[record(0, 0, false)]);
        let err = run(&args(&tmp.path().join("m2"), &[&a, &c], false)).unwrap_err().to_string();
        assert!(err.contains("different outcomes"), "{err}");
    }
}
