//! Success tables from episode records: `summary.csv`, `summary.json`, `summary.md`.
//!
//! A pure function of the records plus the run's stamp, so `geopredict-eval summarize DIR`
//! rebuilds them without a simulator. Infrastructure failures are listed but never counted
//! as trials: they say nothing about the policy.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use serde::Serialize;

use super::records::{read_records, read_run_info, write_atomic, EpisodeRecord, FailureKind, RunInfo};

/// One row of the tables: a task, a suite, or everything.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Row {
    pub suite: String,
    /// `None` on suite and overall rows.
    pub task_index: Option<usize>,
    pub task_name: String,
    pub successes: usize,
    /// Episodes that ran to an outcome (infra failures excluded).
    pub trials: usize,
    pub infra_failures: usize,
    pub success_pct: f64,
    pub wilson_low_pct: f64,
    pub wilson_high_pct: f64,
    /// `--instruction-shift`: episodes in which the prompted task's goal held, of those whose
    /// scene has that goal's objects (absent for runs with each task's own instruction).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub prompted_goal_reached: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub prompted_goal_trials: Option<usize>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    pub run: RunInfo,
    pub tasks: Vec<Row>,
    pub suites: Vec<Row>,
    pub overall: Row,
}

/// Wilson score interval at 95 % (z = 1.96), in percent. (0, 0) when n = 0.
pub fn wilson_95(successes: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 0.0);
    }
    let z = 1.959_963_984_540_054_f64;
    let n_f = n as f64;
    let p = successes as f64 / n_f;
    let denom = 1.0 + z * z / n_f;
    let centre = (p + z * z / (2.0 * n_f)) / denom;
    let half = z * (p * (1.0 - p) / n_f + z * z / (4.0 * n_f * n_f)).sqrt() / denom;
    // The bounds are exactly 0 and 1 at 0 and n successes; rounding would leave ~1e-16.
    let lo = if successes == 0 { 0.0 } else { (centre - half).max(0.0) };
    let hi = if successes == n { 1.0 } else { (centre + half).min(1.0) };
    (lo * 100.0, hi * 100.0)
}

fn row(suite: &str, task_index: Option<usize>, task_name: &str, recs: &[&EpisodeRecord]) -> Row {
    let infra = recs.iter().filter(|r| r.failure_kind == Some(FailureKind::Infra)).count();
    let trials = recs.len() - infra;
    let successes = recs.iter().filter(|r| r.success).count();
    let (lo, hi) = wilson_95(successes, trials);
    let prompted: Vec<bool> = recs.iter().filter(|r| r.failure_kind != Some(FailureKind::Infra)).filter_map(|r| r.instruction_goal_reached).collect();
    let shifted = recs.iter().any(|r| r.instruction_task.is_some());
    Row {
        suite: suite.to_string(),
        task_index,
        task_name: task_name.to_string(),
        successes,
        trials,
        infra_failures: infra,
        success_pct: if trials == 0 { 0.0 } else { 100.0 * successes as f64 / trials as f64 },
        wilson_low_pct: lo,
        wilson_high_pct: hi,
        prompted_goal_reached: shifted.then(|| prompted.iter().filter(|&&g| g).count()),
        prompted_goal_trials: shifted.then_some(prompted.len()),
    }
}

/// Aggregates records into task, suite and overall rows (suites in first-seen order, tasks
/// by index).
pub fn summarize(run: &RunInfo, records: &[EpisodeRecord]) -> Summary {
    let mut suite_order: Vec<String> = Vec::new();
    let mut by_task: BTreeMap<(usize, usize), Vec<&EpisodeRecord>> = BTreeMap::new();
    for r in records {
        if !suite_order.contains(&r.suite) {
            suite_order.push(r.suite.clone());
        }
        let s = suite_order.iter().position(|s| s == &r.suite).unwrap();
        by_task.entry((s, r.task_index)).or_default().push(r);
    }
    let tasks = by_task
        .iter()
        .map(|((s, t), recs)| row(&suite_order[*s], Some(*t), &recs[0].task_name, recs))
        .collect();
    let suites = suite_order
        .iter()
        .map(|s| {
            let recs: Vec<&EpisodeRecord> = records.iter().filter(|r| &r.suite == s).collect();
            row(s, None, "", &recs)
        })
        .collect();
    let all: Vec<&EpisodeRecord> = records.iter().collect();
    Summary { run: run.clone(), tasks, suites, overall: row("all", None, "", &all) }
}

impl Summary {
    pub fn write(&self, dir: &Path) -> Result<()> {
        write_atomic(&dir.join("summary.json"), serde_json::to_string_pretty(self)?.as_bytes())?;
        write_atomic(&dir.join("summary.csv"), self.csv()?.as_bytes())?;
        write_atomic(&dir.join("summary.md"), self.markdown().as_bytes())?;
        Ok(())
    }

    fn rows(&self) -> impl Iterator<Item = (&'static str, &Row)> {
        let overall = (self.suites.len() > 1).then_some(("overall", &self.overall));
        self.tasks
            .iter()
            .map(|r| ("task", r))
            .chain(self.suites.iter().map(|r| ("suite", r)))
            .chain(overall)
    }

    /// One row per task, suite and (with several suites) overall; stamp columns repeat the
    /// protocol hash and git revision so a CSV row is traceable on its own.
    pub fn csv(&self) -> Result<String> {
        let mut w = csv::Writer::from_writer(Vec::new());
        let shifted = self.run.instruction_shift.is_some();
        let mut header = vec![
            "level", "suite", "task_index", "task_name", "successes", "trials", "infra_failures", "success_pct",
            "wilson95_low_pct", "wilson95_high_pct", "policy", "protocol", "protocol_hash", "git_revision",
        ];
        if shifted {
            header.extend(["prompted_goal_reached", "prompted_goal_trials"]);
        }
        w.write_record(&header)?;
        for (level, r) in self.rows() {
            let mut fields = vec![
                level.to_string(),
                r.suite.clone(),
                r.task_index.map(|t| t.to_string()).unwrap_or_default(),
                r.task_name.clone(),
                r.successes.to_string(),
                r.trials.to_string(),
                r.infra_failures.to_string(),
                format!("{:.1}", r.success_pct),
                format!("{:.1}", r.wilson_low_pct),
                format!("{:.1}", r.wilson_high_pct),
                self.run.policy.clone(),
                self.run.protocol.clone(),
                self.run.protocol_hash.clone(),
                self.run.git_revision.clone(),
            ];
            if shifted {
                let show = |v: Option<usize>| v.map(|n| n.to_string()).unwrap_or_default();
                fields.extend([show(r.prompted_goal_reached), show(r.prompted_goal_trials)]);
            }
            w.write_record(&fields)?;
        }
        Ok(String::from_utf8(w.into_inner()?)?)
    }

    pub fn markdown(&self) -> String {
        let run = &self.run;
        let packages: Vec<String> = run.packages.iter().map(|(k, v)| format!("{k} {v}")).collect();
        let mut md = format!(
            "# geopredict-eval results\n\n\
             - policy: `{}`\n- protocol: `{}` (hash `{}`)\n- python stack: {} ({})\n- git revision: `{}`\n\
             - harness: {}\n- date: {}\n\n\
             | suite | task | success | trials | success % | Wilson 95 % | infra failures |\n\
             |---|---|---:|---:|---:|---|---:|\n",
            run.policy,
            run.protocol,
            run.protocol_hash,
            run.python_stack,
            packages.join(", "),
            run.git_revision,
            run.harness_version,
            run.created,
        );
        if let Some(t) = &run.trained_on {
            // The last line of the header list, above the table.
            let at = md.find("\n\n| suite |").expect("table header");
            md.insert_str(at, &format!("\n- policy trained on: {t}"));
        }
        if let Some(k) = run.instruction_shift {
            let at = md.find("\n\n| suite |").expect("table header");
            md.insert_str(at, &format!("\n- instructions: shifted by {k}: task t prompted with task (t + {k}) mod n's, n the suite's tasks (success is still t's own goal; the last column: the prompted task's goal reached, of the episodes whose scene has its objects)"));
            md = md.replace("| infra failures |\n|---|---|---:|---:|---:|---|---:|\n", "| infra failures | prompted task's goal |\n|---|---|---:|---:|---:|---|---:|---:|\n");
        }
        for (level, r) in self.rows() {
            let task = match (level, r.task_index) {
                ("task", Some(t)) => format!("{t}: {}", r.task_name),
                _ => format!("**{level}**"),
            };
            md.push_str(&format!(
                "| {} | {} | {} | {} | {:.1} | {:.1}–{:.1} | {} |",
                r.suite, task, r.successes, r.trials, r.success_pct, r.wilson_low_pct, r.wilson_high_pct, r.infra_failures
            ));
            if run.instruction_shift.is_some() {
                md.push_str(&format!(" {} / {} |", r.prompted_goal_reached.unwrap_or(0), r.prompted_goal_trials.unwrap_or(0)));
            }
            md.push('\n');
        }
        md
    }
}

/// Rebuilds the tables of a run folder from its records.
pub fn write_summary(dir: &std::path::Path) -> Result<Summary> {
    let info = read_run_info(dir)?
        .with_context(|| format!("{} has no run.json: not a geopredict-eval run folder", dir.display()))?;
    let records = read_records(dir)?;
    let summary = summarize(&info, &records);
    summary.write(dir)?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::results::records::tests::record;

    fn info() -> RunInfo {
        serde_json::from_value(serde_json::json!({
            "harness_version": "0.1.0", "git_revision": "abc123", "protocol": "openpi", "protocol_hash": "h",
            "protocol_settings": null, "policy": "zero", "python_stack": "reference",
            "packages": {"mujoco": "2.3.7"}, "created": "2026-12-13", "command": []
        }))
        .unwrap()
    }

    #[test]
    fn wilson_matches_known_values() {
        // 8/10: the textbook Wilson 95 % interval is 49.0 % to 94.3 %.
        let (lo, hi) = wilson_95(8, 10);
        assert!((lo - 49.02).abs() < 0.05 && (hi - 94.33).abs() < 0.05, "{lo} {hi}");
        let (lo, hi) = wilson_95(0, 50);
        assert_eq!(lo, 0.0);
        assert!((hi - 7.13).abs() < 0.05, "{hi}");
        assert_eq!(wilson_95(0, 0), (0.0, 0.0));
        assert_eq!(wilson_95(5, 5).1, 100.0);
    }

    #[test]
    fn infra_failures_are_not_trials() {
        let mut recs = vec![record(0, 0, true), record(0, 1, false), record(1, 0, true)];
        let mut infra = record(1, 1, false);
        infra.failure_kind = Some(FailureKind::Infra);
        recs.push(infra);
        let s = summarize(&info(), &recs);
        assert_eq!(s.tasks.len(), 2);
        assert_eq!((s.tasks[1].successes, s.tasks[1].trials, s.tasks[1].infra_failures), (1, 1, 1));
        assert_eq!((s.overall.successes, s.overall.trials), (2, 3));
        assert!((s.suites[0].success_pct - 66.666).abs() < 0.01);
    }

    #[test]
    fn tables_carry_the_stamp() {
        let s = summarize(&info(), &[record(0, 0, true), record(0, 1, false)]);
        let md = s.markdown();
        assert!(md.contains("`openpi` (hash `h`)") && md.contains("mujoco 2.3.7") && md.contains("abc123"));
        assert!(md.contains("| libero-object | 0: task0 | 1 | 2 | 50.0 |"), "{md}");
        let csv = s.csv().unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 3, "{csv}"); // header, task, suite (single suite: no overall row)
        assert!(lines[1].starts_with("task,libero-object,0,task0,1,2,0,50.0,"));
        assert!(lines[1].ends_with(",zero,openpi,h,abc123"));
    }
}
