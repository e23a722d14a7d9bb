//! `geopredict-eval report RUN [--baseline RUN] [--history FILE]`: what a nightly table needs.
//!
//! Success per task and suite with Wilson intervals; against a baseline run, the paired change
//! on the episodes both ran with an exact McNemar test (the two runs see the same init states,
//! so a paired test is the right one and far stronger than comparing two rates); the paper's
//! numbers beside ours where the suite matches; one history row per run and suite, plotted.
//!
//! Flags: a suite is flagged when its p < alpha; a task when its Holm-corrected p (over all
//! tasks of the report) is < alpha, so 40 tasks of an unchanged policy do not raise an alarm
//! every other night.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, ensure, Context, Result};
use serde::Serialize;

use crate::results::records::{read_records, read_run_info, write_atomic, EpisodeRecord, FailureKind, RunInfo};
use crate::results::records::EpisodeKey;
use crate::results::summary::{summarize, Row};

#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// The run folder to report on.
    pub run: PathBuf,
    /// A run to compare with (last night's, say): paired on the episodes both ran.
    #[arg(long)]
    pub baseline: Option<PathBuf>,
    /// Append one row per suite of this run to FILE (a CSV, created if absent; a run reported
    /// again replaces its rows) and plot the history to FILE with a .png extension.
    #[arg(long, value_name = "FILE")]
    pub history: Option<PathBuf>,
    /// Folder for report.md, report.csv and report.json (default: RUN/report).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Exit 1 when a suite or task regressed significantly against --baseline (for CI).
    #[arg(long)]
    pub fail_on_regression: bool,
    /// Significance level of the McNemar tests.
    #[arg(long, default_value_t = 0.05)]
    pub alpha: f64,
}

/// Exact two-sided McNemar test: `lost` episodes the baseline solved and this run did not,
/// `gained` the reverse. p = P(a Binomial(lost + gained, 1/2) is as far from the middle),
/// 1 when there are no discordant pairs.
pub fn mcnemar_exact_p(lost: usize, gained: usize) -> f64 {
    let n = lost + gained;
    if n == 0 {
        return 1.0;
    }
    let k = lost.min(gained);
    // Log-space binomial terms: 0.5^n underflows past n = 1074.
    let mut log_term = -(n as f64) * std::f64::consts::LN_2;
    let mut terms = Vec::with_capacity(k + 1);
    for i in 0..=k {
        terms.push(log_term);
        log_term += ((n - i) as f64).ln() - ((i + 1) as f64).ln();
    }
    let max = terms.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let tail = max.exp() * terms.iter().map(|t| (t - max).exp()).sum::<f64>();
    (2.0 * tail).min(1.0)
}

/// Holm's step-down adjustment of p-values (same order as given).
pub fn holm(ps: &[f64]) -> Vec<f64> {
    let m = ps.len();
    let mut order: Vec<usize> = (0..m).collect();
    order.sort_by(|&a, &b| ps[a].total_cmp(&ps[b]));
    let mut out = vec![1.0; m];
    let mut running: f64 = 0.0;
    for (rank, &i) in order.iter().enumerate() {
        running = running.max(((m - rank) as f64 * ps[i]).min(1.0));
        out[i] = running;
    }
    out
}

/// The change against the baseline on the episodes both ran to an outcome.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Paired {
    /// Shared episodes (infra failures in either run left out).
    pub n: usize,
    pub baseline_successes_all: usize,
    pub baseline_trials_all: usize,
    pub baseline_pct: f64,
    /// Solved by the baseline, not by this run.
    pub lost: usize,
    /// Solved by this run, not by the baseline.
    pub gained: usize,
    /// Percentage points on the shared episodes: (gained - lost) / n.
    pub delta_pct: f64,
    pub p_value: f64,
    /// Holm-corrected over the report's tasks (task rows), or equal to p (suite rows).
    pub p_adjusted: f64,
    pub regression: bool,
    pub improvement: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReportRow {
    #[serde(flatten)]
    pub ours: Row,
    pub baseline: Option<Paired>,
    /// The paper's success % for this suite, by method (suite rows of LIBERO suites).
    pub paper: BTreeMap<String, f64>,
}

#[derive(Debug, Serialize)]
pub struct Report {
    pub run: String,
    pub run_info: RunInfo,
    pub baseline: Option<String>,
    pub alpha: f64,
    pub tasks: Vec<ReportRow>,
    pub suites: Vec<ReportRow>,
    /// The run's RoboCasa tasks in the paper's Table 1 layout, beside its four methods.
    pub robocasa_paper_layout: Option<crate::robocasa::PaperLayout>,
}

type Outcomes = BTreeMap<EpisodeKey, bool>;

/// Success per episode that ran to an outcome.
fn outcomes(records: &[EpisodeRecord]) -> Outcomes {
    records.iter().filter(|r| r.failure_kind != Some(FailureKind::Infra)).map(|r| (r.key(), r.success)).collect()
}

fn paired(ours: &Outcomes, base: &Outcomes, base_row: (usize, usize), keep: impl Fn(&EpisodeKey) -> bool) -> Paired {
    let (mut n, mut lost, mut gained) = (0, 0, 0);
    for (k, &now) in ours.iter().filter(|(k, _)| keep(k)) {
        if let Some(&then) = base.get(k) {
            n += 1;
            lost += usize::from(then && !now);
            gained += usize::from(!then && now);
        }
    }
    let p = mcnemar_exact_p(lost, gained);
    Paired {
        n,
        baseline_successes_all: base_row.0,
        baseline_trials_all: base_row.1,
        baseline_pct: if base_row.1 == 0 { 0.0 } else { 100.0 * base_row.0 as f64 / base_row.1 as f64 },
        lost,
        gained,
        delta_pct: if n == 0 { 0.0 } else { 100.0 * (gained as f64 - lost as f64) / n as f64 },
        p_value: p,
        p_adjusted: p,
        regression: false,
        improvement: false,
    }
}

/// The paper's Table 2 (LIBERO): benchmark (or `average` of the four) -> method -> success %.
pub fn paper_libero() -> Result<BTreeMap<String, BTreeMap<String, f64>>> {
    let text = include_str!("../../../tasks/paper/libero_table2.csv");
    let mut r = csv::Reader::from_reader(text.as_bytes());
    let header: Vec<String> = r.headers()?.iter().map(String::from).collect();
    let mut out: BTreeMap<String, BTreeMap<String, f64>> = BTreeMap::new();
    for row in r.records() {
        let row = row?;
        for (col, v) in header.iter().zip(row.iter()).skip(1) {
            out.entry(col.clone()).or_default().insert(row[0].to_string(), v.parse().with_context(|| format!("paper table value {v:?}"))?);
        }
    }
    Ok(out)
}

/// Paper methods shown in the Markdown table (the JSON has them all).
const PAPER_SHOWN: [&str; 2] = ["GeoPredict", "pi0 (reproduced baseline)"];

fn load(dir: &Path) -> Result<(RunInfo, Vec<EpisodeRecord>)> {
    let info = read_run_info(dir)?.with_context(|| format!("{} has no run.json: not a geopredict-eval run folder", dir.display()))?;
    Ok((info, read_records(dir)?))
}

pub fn build(args: &ReportArgs) -> Result<Report> {
    ensure!(args.alpha > 0.0 && args.alpha < 1.0, "--alpha must be between 0 and 1");
    let (info, records) = load(&args.run)?;
    if records.is_empty() {
        bail!("{} has no finished episodes to report on", args.run.display());
    }
    let summary = summarize(&info, &records);
    let ours = outcomes(&records);
    let base = match &args.baseline {
        Some(dir) => {
            let (binfo, brecs) = load(dir)?;
            if binfo.protocol_hash != info.protocol_hash {
                eprintln!(
                    "warning: the baseline ran protocol {} ({}), this run {} ({}): deltas compare different protocols",
                    binfo.protocol, binfo.protocol_hash, info.protocol, info.protocol_hash
                );
            }
            Some((summarize(&binfo, &brecs), outcomes(&brecs)))
        }
        None => None,
    };
    let benchmark_of: BTreeMap<String, String> = records.iter().map(|r| (r.suite.clone(), r.benchmark.clone())).collect();
    let paper = paper_libero()?;

    let base_row = |suite: &str, task: Option<usize>| -> (usize, usize) {
        let Some((s, _)) = &base else { return (0, 0) };
        let rows = if task.is_some() { &s.tasks } else { &s.suites };
        rows.iter().find(|r| r.suite == suite && r.task_index == task).map_or((0, 0), |r| (r.successes, r.trials))
    };
    let mut tasks: Vec<ReportRow> = summary
        .tasks
        .iter()
        .map(|r| {
            let bench = benchmark_of.get(&r.suite).cloned().unwrap_or_default();
            let baseline = base.as_ref().map(|(_, b)| paired(&ours, b, base_row(&r.suite, r.task_index), |k| k.0 == bench && Some(k.1) == r.task_index));
            ReportRow { ours: r.clone(), baseline, paper: BTreeMap::new() }
        })
        .collect();
    let mut suites: Vec<ReportRow> = summary
        .suites
        .iter()
        .map(|r| {
            let bench = benchmark_of.get(&r.suite).cloned().unwrap_or_default();
            let baseline = base.as_ref().map(|(_, b)| paired(&ours, b, base_row(&r.suite, None), |k| k.0 == bench));
            ReportRow { ours: r.clone(), baseline, paper: paper.get(&bench).cloned().unwrap_or_default() }
        })
        .collect();
    // Several suites: an overall row (pooled episodes), beside the paper's four-suite average
    // when the run holds exactly LIBERO's four suites.
    if summary.suites.len() > 1 {
        let base_all = base.as_ref().map_or((0, 0), |(s, _)| (s.overall.successes, s.overall.trials));
        let baseline = base.as_ref().map(|(_, b)| paired(&ours, b, base_all, |_| true));
        let four = ["libero_spatial", "libero_object", "libero_goal", "libero_10"];
        let benches: std::collections::BTreeSet<&str> = benchmark_of.values().map(String::as_str).collect();
        let is_libero = benches.len() == 4 && four.iter().all(|b| benches.contains(b));
        let paper = if is_libero { paper.get("average").cloned().unwrap_or_default() } else { BTreeMap::new() };
        suites.push(ReportRow { ours: summary.overall.clone(), baseline, paper });
    }
    // Flags: Holm over the task rows, plain alpha on suite rows.
    let ps: Vec<f64> = tasks.iter().filter_map(|t| t.baseline.as_ref().map(|b| b.p_value)).collect();
    let adjusted = holm(&ps);
    for (t, p) in tasks.iter_mut().filter(|t| t.baseline.is_some()).zip(adjusted) {
        let b = t.baseline.as_mut().unwrap();
        b.p_adjusted = p;
    }
    for row in tasks.iter_mut().chain(suites.iter_mut()) {
        if let Some(b) = row.baseline.as_mut() {
            let significant = b.p_adjusted < args.alpha;
            b.regression = significant && b.lost > b.gained;
            b.improvement = significant && b.gained > b.lost;
        }
    }
    let robocasa: BTreeMap<String, (usize, usize)> =
        summary.tasks.iter().filter(|r| r.suite == "robocasa").map(|r| (r.task_name.clone(), (r.successes, r.trials))).collect();
    let robocasa_paper_layout = match robocasa.is_empty() {
        true => None,
        false => Some(crate::robocasa::paper_layout(&format!("this run (`{}`)", info.policy), &robocasa)?),
    };
    Ok(Report {
        run: args.run.display().to_string(),
        run_info: info,
        baseline: args.baseline.as_ref().map(|d| d.display().to_string()),
        alpha: args.alpha,
        tasks,
        suites,
        robocasa_paper_layout,
    })
}

/// A p-value for people: three decimals, or two significant digits below 0.001.
fn fmt_p(p: f64) -> String {
    if p < 1e-3 {
        format!("{p:.1e}")
    } else {
        format!("{p:.3}")
    }
}

fn pct(r: &Row) -> String {
    format!("{:.1}", r.success_pct)
}

impl Report {
    pub fn regressions(&self) -> Vec<String> {
        self.suites
            .iter()
            .chain(&self.tasks)
            .filter(|r| r.baseline.as_ref().is_some_and(|b| b.regression))
            .map(|r| {
                let b = r.baseline.as_ref().unwrap();
                let what = match r.ours.task_index {
                    Some(t) => format!("{} task {t}", r.ours.suite),
                    None => r.ours.suite.clone(),
                };
                format!("{what} {:+.1} points (lost {}, gained {}, p = {})", b.delta_pct, b.lost, b.gained, fmt_p(b.p_adjusted))
            })
            .collect()
    }

    pub fn markdown(&self) -> String {
        let i = &self.run_info;
        let mut md = format!(
            "# geopredict-eval report\n\n- run: `{}`\n- policy: `{}` (checkpoint {})\n- protocol: `{}` (hash `{}`), {} stack, git `{}`, {}\n",
            self.run,
            i.policy,
            i.checkpoint_hash.as_deref().unwrap_or("none"),
            i.protocol,
            i.protocol_hash,
            i.python_stack,
            i.git_revision,
            i.created
        );
        if let Some(b) = &self.baseline {
            md.push_str(&format!(
                "- baseline: `{b}`. Δ: percentage points on the episodes both runs finished; p: exact two-sided McNemar test on them (tasks: Holm-corrected over the {} tasks); flagged at α = {}\n",
                self.tasks.len(),
                self.alpha
            ));
        }
        md.push_str("\n## Suites\n\n");
        let has_base = self.baseline.is_some();
        let mut head = "| suite | success | trials | success % | Wilson 95 % | infra |".to_string();
        let mut rule = "|---|---:|---:|---:|---|---:|".to_string();
        if has_base {
            head.push_str(" baseline % | Δ (paired) | lost / gained | p | |");
            rule.push_str("---:|---:|---:|---:|---|");
        }
        for m in PAPER_SHOWN {
            head.push_str(&format!(" paper: {m} |"));
            rule.push_str("---:|");
        }
        md.push_str(&format!("{head}\n{rule}\n"));
        for r in &self.suites {
            md.push_str(&self.line(r, &r.ours.suite));
            for m in PAPER_SHOWN {
                md.push_str(&format!(" {} |", r.paper.get(m).map_or("".into(), |v| format!("{v:.1}"))));
            }
            md.push('\n');
        }
        if self.suites.iter().any(|r| !r.paper.is_empty()) {
            md.push_str("\nPaper: Table 2 of GeoPredict (CVPR 2026), 500 trials per suite (`tasks/paper/`; report.json has every method).\n");
        }
        if let Some(layout) = &self.robocasa_paper_layout {
            md.push_str("\n## RoboCasa in the paper's layout\n\n");
            md.push_str(&layout.markdown());
            md.push_str("\nPaper: Table 1 of GeoPredict (CVPR 2026), Human-50, 50 trials per task (`tasks/paper/robocasa_human50_table1.csv`).\n");
            if let Some(rc) = &self.run_info.robocasa {
                md.push_str(&match rc.task_names.as_str() {
                    "1.0" => format!(
                        "This run: RoboCasa {}, RoboCasa365's tasks standing for the paper's v0.2 tasks (`tasks/robocasa.toml`, column `v1`; their horizons are v1.0's): not the paper's envs.\n",
                        rc.version
                    ),
                    _ => format!("This run: RoboCasa {}, the paper's v0.2 tasks.\n", rc.version),
                });
            }
        }
        md.push_str("\n## Tasks\n\n");
        let mut head = "| suite | task | success | trials | success % | Wilson 95 % | infra |".to_string();
        let mut rule = "|---|---|---:|---:|---:|---|---:|".to_string();
        if has_base {
            head.push_str(" baseline % | Δ (paired) | lost / gained | p (Holm) | |");
            rule.push_str("---:|---:|---:|---:|---|");
        }
        md.push_str(&format!("{head}\n{rule}\n"));
        for r in &self.tasks {
            let name = format!("{} | {}: {}", r.ours.suite, r.ours.task_index.unwrap_or(0), r.ours.task_name);
            md.push_str(&self.line(r, &name));
            md.push('\n');
        }
        md
    }

    fn line(&self, r: &ReportRow, name: &str) -> String {
        let o = &r.ours;
        let mut s = format!("| {name} | {} | {} | {} | {:.1}–{:.1} | {} |", o.successes, o.trials, pct(o), o.wilson_low_pct, o.wilson_high_pct, o.infra_failures);
        if let Some(b) = &r.baseline {
            let flag = if b.regression {
                "**regression**"
            } else if b.improvement {
                "improvement"
            } else {
                ""
            };
            s.push_str(&format!(" {:.1} | {:+.1} (n = {}) | {} / {} | {} | {flag} |", b.baseline_pct, b.delta_pct, b.n, b.lost, b.gained, fmt_p(b.p_adjusted)));
        }
        s
    }

    pub fn csv(&self) -> Result<String> {
        let mut w = csv::Writer::from_writer(Vec::new());
        w.write_record([
            "level", "suite", "task_index", "task_name", "successes", "trials", "infra_failures", "success_pct", "wilson95_low_pct", "wilson95_high_pct",
            "baseline_pct", "paired_n", "lost", "gained", "delta_pct", "mcnemar_p", "mcnemar_p_adjusted", "regression", "paper_geopredict_pct",
            "paper_pi0_reproduced_pct",
        ])?;
        let opt = |v: Option<String>| v.unwrap_or_default();
        for (level, r) in self.tasks.iter().map(|r| ("task", r)).chain(self.suites.iter().map(|r| ("suite", r))) {
            let o = &r.ours;
            let b = r.baseline.as_ref();
            w.write_record([
                level.to_string(),
                o.suite.clone(),
                o.task_index.map(|t| t.to_string()).unwrap_or_default(),
                o.task_name.clone(),
                o.successes.to_string(),
                o.trials.to_string(),
                o.infra_failures.to_string(),
                format!("{:.1}", o.success_pct),
                format!("{:.1}", o.wilson_low_pct),
                format!("{:.1}", o.wilson_high_pct),
                opt(b.map(|b| format!("{:.1}", b.baseline_pct))),
                opt(b.map(|b| b.n.to_string())),
                opt(b.map(|b| b.lost.to_string())),
                opt(b.map(|b| b.gained.to_string())),
                opt(b.map(|b| format!("{:.1}", b.delta_pct))),
                opt(b.map(|b| format!("{:.6}", b.p_value))),
                opt(b.map(|b| format!("{:.6}", b.p_adjusted))),
                opt(b.map(|b| b.regression.to_string())),
                opt(r.paper.get(PAPER_SHOWN[0]).map(|v| format!("{v:.1}"))),
                opt(r.paper.get(PAPER_SHOWN[1]).map(|v| format!("{v:.1}"))),
            ])?;
        }
        Ok(String::from_utf8(w.into_inner()?)?)
    }
}

pub const HISTORY_HEADER: [&str; 19] = [
    "run_id", "date", "run", "policy", "checkpoint_hash", "protocol", "protocol_hash", "git_revision", "suite", "successes", "trials",
    "success_pct", "wilson95_low_pct", "wilson95_high_pct", "infra_failures", "baseline", "delta_pct", "mcnemar_p", "regression",
];

/// A run's identity in the history: its run.json's content (a folder can move).
fn run_id(dir: &Path) -> Result<String> {
    crate::results::stamp::files_hash(&[dir.join(crate::results::records::RUN_FILE)])
}

/// Adds (or replaces) this run's rows, one per suite, keeping every other row as it was.
pub fn update_history(path: &Path, report: &Report) -> Result<usize> {
    let mut rows: Vec<Vec<String>> = Vec::new();
    if path.exists() {
        let mut r = csv::Reader::from_path(path).with_context(|| format!("cannot read {}", path.display()))?;
        let header: Vec<String> = r.headers()?.iter().map(String::from).collect();
        if header != HISTORY_HEADER {
            bail!("{} is not a geopredict-eval history (its header is not {}); choose another --history", path.display(), HISTORY_HEADER.join(","));
        }
        for (i, row) in r.records().enumerate() {
            let row = row.with_context(|| format!("{} row {} is corrupt; fix or move the file, or choose another --history", path.display(), i + 2))?;
            rows.push(row.iter().map(String::from).collect());
        }
    }
    let id = run_id(Path::new(&report.run))?;
    rows.retain(|r| r[0] != id);
    let i = &report.run_info;
    let run = std::fs::canonicalize(&report.run).map(|p| p.display().to_string()).unwrap_or_else(|_| report.run.clone());
    for s in &report.suites {
        let o = &s.ours;
        let b = s.baseline.as_ref();
        rows.push(vec![
            id.clone(),
            i.created.clone(),
            run.clone(),
            i.policy.clone(),
            i.checkpoint_hash.clone().unwrap_or_default(),
            i.protocol.clone(),
            i.protocol_hash.clone(),
            i.git_revision.clone(),
            o.suite.clone(),
            o.successes.to_string(),
            o.trials.to_string(),
            format!("{:.2}", o.success_pct),
            format!("{:.2}", o.wilson_low_pct),
            format!("{:.2}", o.wilson_high_pct),
            o.infra_failures.to_string(),
            report.baseline.clone().unwrap_or_default(),
            b.map(|b| format!("{:.2}", b.delta_pct)).unwrap_or_default(),
            b.map(|b| format!("{:.6}", b.p_value)).unwrap_or_default(),
            b.map(|b| b.regression.to_string()).unwrap_or_default(),
        ]);
    }
    // Oldest first, by the runs' creation time (ISO 8601 sorts as text); stable otherwise.
    rows.sort_by(|a, b| a[1].cmp(&b[1]));
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(HISTORY_HEADER)?;
    for r in &rows {
        w.write_record(r)?;
    }
    write_atomic(path, &w.into_inner()?)?;
    Ok(rows.len())
}

/// The history's plot through matplotlib in the pinned Python env (like train's losses.png).
fn plot_history(csv: &Path, png: &Path) -> Result<()> {
    let env = geopredict_envs::pyenv::ensure(geopredict_envs::pyenv::Stack::Reference)?;
    let script = geopredict_envs::pyenv::project_root().join("envs/python/tools/plot_history.py");
    let out = std::process::Command::new(env.python()).arg(script).arg(csv).arg(png).output()?;
    ensure!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or(""));
    Ok(())
}

pub fn run(args: &ReportArgs) -> Result<ExitCode> {
    let report = build(args)?;
    let out = args.out.clone().unwrap_or_else(|| args.run.join("report"));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let md = report.markdown();
    write_atomic(&out.join("report.md"), md.as_bytes())?;
    write_atomic(&out.join("report.csv"), report.csv()?.as_bytes())?;
    write_atomic(&out.join("report.json"), serde_json::to_string_pretty(&report)?.as_bytes())?;
    print!("{md}");
    println!("\nreport: {}", out.display());
    if let Some(history) = &args.history {
        let rows = update_history(history, &report)?;
        let png = history.with_extension("png");
        match plot_history(history, &png) {
            Ok(()) => println!("history: {} ({rows} rows), plot {}", history.display(), png.display()),
            Err(e) => eprintln!("warning: {} not drawn ({e:#}); {} has the numbers", png.display(), history.display()),
        }
    }
    let regressions = report.regressions();
    if args.fail_on_regression && !regressions.is_empty() {
        bail!("significant regression against {}: {}", report.baseline.as_deref().unwrap_or(""), regressions.join("; "));
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::results::records::tests::{info, record};
    use crate::results::records::RunDir;

    #[test]
    fn mcnemar_matches_hand_computed_cases() {
        // No discordant pairs (all concordant): nothing to test, p = 1.
        assert_eq!(mcnemar_exact_p(0, 0), 1.0);
        // 1 vs 0: P(X <= 0 or X >= 1) of Binomial(1, 1/2) = 1.
        assert_eq!(mcnemar_exact_p(1, 0), 1.0);
        // 5 vs 0: 2 * 0.5^5 = 0.0625.
        assert!((mcnemar_exact_p(5, 0) - 0.0625).abs() < 1e-15);
        assert_eq!(mcnemar_exact_p(0, 5), mcnemar_exact_p(5, 0));
        // 6 vs 0: 2 / 64 = 0.03125 (the smallest one-sided case below 0.05).
        assert!((mcnemar_exact_p(6, 0) - 0.03125).abs() < 1e-15);
        // 8 vs 2: 2 * (1 + 10 + 45) / 1024 = 0.109375.
        assert!((mcnemar_exact_p(8, 2) - 0.109375).abs() < 1e-15);
        // Balanced: 10 vs 10 gives 1 (capped).
        assert_eq!(mcnemar_exact_p(10, 10), 1.0);
        // Extreme one-sided, past f64's 0.5^n underflow: 2 * 0.5^1500 = 2^-1499 is subnormal-free
        // in log space; it must be positive and tiny, not 0 or NaN.
        let p = mcnemar_exact_p(1500, 0);
        assert!(p == 0.0 || (p > 0.0 && p < 1e-300), "{p}");
        let p = mcnemar_exact_p(1000, 0);
        assert!((p.log2() - (-999.0)).abs() < 1e-9, "{p}");
        // A large balanced-ish case stays within [0, 1] and is not significant.
        let p = mcnemar_exact_p(260, 240);
        assert!(p > 0.05 && p <= 1.0, "{p}");
    }

    #[test]
    fn holm_adjusts_step_down() {
        let adj = holm(&[0.01, 0.04, 0.03, 0.5]);
        // Sorted 0.01, 0.03, 0.04, 0.5 -> 0.04, 0.09, 0.09 (monotone), 0.5.
        let want = [0.04, 0.09, 0.09, 0.5];
        for (a, w) in adj.iter().zip(want) {
            assert!((a - w).abs() < 1e-12, "{adj:?}");
        }
    }

    fn folder(root: &Path, name: &str, recs: &[EpisodeRecord]) -> PathBuf {
        let dir = root.join(name);
        let mut run = RunDir::open(&dir, &info("abc", "zero")).unwrap();
        for r in recs {
            run.append(r).unwrap();
        }
        dir
    }

    fn args(run: &Path, baseline: Option<&Path>) -> ReportArgs {
        ReportArgs { run: run.into(), baseline: baseline.map(Into::into), history: None, out: None, fail_on_regression: true, alpha: 0.05 }
    }

    #[test]
    fn a_paired_regression_is_flagged_and_fails_the_run() {
        let tmp = tempfile::tempdir().unwrap();
        // Task 0: the baseline solved 0-9, this run only 0-1: 8 lost, 0 gained, p = 2/256.
        // Task 1: unchanged. Infra failures are left out of the pairs.
        let mut base: Vec<EpisodeRecord> = (0..10).map(|i| record(0, i, true)).collect();
        base.extend((0..10).map(|i| record(1, i, i < 5)));
        let mut now: Vec<EpisodeRecord> = (0..10).map(|i| record(0, i, i < 2)).collect();
        now.extend((0..10).map(|i| record(1, i, i < 5)));
        now[9].failure_kind = Some(FailureKind::Infra);
        let (b, n) = (folder(tmp.path(), "base", &base), folder(tmp.path(), "now", &now));
        let report = build(&args(&n, Some(&b))).unwrap();
        let t0 = report.tasks[0].baseline.as_ref().unwrap();
        assert_eq!((t0.n, t0.lost, t0.gained), (9, 7, 0));
        assert!((t0.p_value - mcnemar_exact_p(7, 0)).abs() < 1e-15);
        assert!((t0.p_adjusted - 2.0 * t0.p_value).abs() < 1e-12, "Holm over 2 tasks");
        assert!(t0.regression && !report.tasks[1].baseline.as_ref().unwrap().regression);
        let suite = report.suites[0].baseline.as_ref().unwrap();
        assert_eq!((suite.lost, suite.gained, suite.n), (7, 0, 19));
        assert!(suite.regression);
        // The paper's LIBERO-object numbers sit beside the suite row; one suite: no overall row.
        assert_eq!(report.suites[0].paper.get("GeoPredict"), Some(&98.2));
        assert_eq!(report.suites.len(), 1);
        let md = report.markdown();
        assert!(md.contains("**regression**") && md.contains("98.2"), "{md}");
        assert!(report.csv().unwrap().lines().count() == 4);
        let err = run(&args(&n, Some(&b))).unwrap_err().to_string();
        assert!(err.contains("significant regression") && err.contains("libero-object task 0"), "{err}");
        // The files were written before the non-zero exit.
        assert!(n.join("report/report.md").exists() && n.join("report/report.json").exists());
        // The same runs the other way round: an improvement, exit 0.
        assert_eq!(run(&args(&b, Some(&n))).unwrap(), ExitCode::SUCCESS);
    }

    #[test]
    fn the_four_libero_suites_get_an_overall_row_beside_the_papers_average() {
        let tmp = tempfile::tempdir().unwrap();
        let mut recs = Vec::new();
        for (suite, bench) in [("libero-spatial", "libero_spatial"), ("libero-object", "libero_object"), ("libero-goal", "libero_goal"), ("libero-long", "libero_10")] {
            for i in 0..2 {
                let mut r = record(0, i, i == 0);
                (r.suite, r.benchmark) = (suite.into(), bench.into());
                recs.push(r);
            }
        }
        let run = folder(tmp.path(), "all", &recs);
        let report = build(&args(&run, Some(&run))).unwrap();
        assert_eq!(report.suites.len(), 5);
        let all = &report.suites[4];
        assert_eq!((all.ours.suite.as_str(), all.ours.successes, all.ours.trials), ("all", 4, 8));
        assert_eq!(all.paper.get("GeoPredict"), Some(&96.5));
        assert_eq!(report.suites[3].paper.get("GeoPredict"), Some(&94.0), "libero-long is the paper's libero_10");
        let b = all.baseline.as_ref().unwrap();
        assert_eq!((b.n, b.lost, b.gained, b.p_value), (8, 0, 0, 1.0), "a run against itself");
    }

    #[test]
    fn robocasa_tasks_are_laid_out_as_the_papers_table_1() {
        let tmp = tempfile::tempdir().unwrap();
        let mut recs = Vec::new();
        for (task, name, solved) in [(0, "PnPCounterToCab", 1), (23, "TurnOffMicrowave", 2)] {
            for i in 0..4 {
                let mut r = record(task, i, i < solved);
                (r.suite, r.benchmark, r.task_name) = ("robocasa".into(), "robocasa".into(), name.into());
                recs.push(r);
            }
        }
        let run = folder(tmp.path(), "rc", &recs);
        let report = build(&args(&run, None)).unwrap();
        let layout = report.robocasa_paper_layout.as_ref().unwrap();
        assert_eq!((layout.columns[0].as_str(), layout.columns[23].as_str(), layout.tasks_run), ("PnP CTC1", "TFM", 2));
        assert_eq!(layout.rows[0].pct[0], Some(25.0));
        assert_eq!(layout.rows[0].pct[23], Some(50.0));
        assert!(layout.rows[0].pct[1..23].iter().all(Option::is_none));
        assert_eq!(layout.rows[0].average, Some(37.5));
        let geo = layout.rows.iter().find(|r| r.method == "GeoPredict").unwrap();
        assert!((geo.average.unwrap() - (32.4 + 82.8) / 2.0).abs() < 1e-9, "the paper's average over the same two tasks");
        let md = report.markdown();
        assert!(md.contains("## RoboCasa in the paper's layout") && md.contains("Avg (2 of 24 tasks)"), "{md}");
        assert!(md.contains("| this run (`zero`) | 25.0 | – |") && md.contains("| GeoPredict | 32.4 | 8.8 |"), "{md}");
        // A LIBERO run has no such section.
        let libero = folder(tmp.path(), "lib", &[record(0, 0, true)]);
        assert!(build(&args(&libero, None)).unwrap().robocasa_paper_layout.is_none());
    }

    #[test]
    fn history_appends_one_row_per_run_and_suite_and_refuses_foreign_files() {
        let tmp = tempfile::tempdir().unwrap();
        let a = folder(tmp.path(), "a", &[record(0, 0, true), record(0, 1, false)]);
        let mut later = info("abc", "zero");
        later.created = "zz-later".into();
        let b_dir = tmp.path().join("b");
        let mut b = RunDir::open(&b_dir, &later).unwrap();
        b.append(&record(0, 0, true)).unwrap();
        drop(b);
        let hist = tmp.path().join("history.csv");
        for (dir, want) in [(&a, 1), (&b_dir, 2), (&a, 2)] {
            let report = build(&args(dir, None)).unwrap();
            assert_eq!(update_history(&hist, &report).unwrap(), want, "reporting a run again replaces its rows");
        }
        let text = std::fs::read_to_string(&hist).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], HISTORY_HEADER.join(","));
        assert!(lines[1].contains(",libero-object,1,2,50.00,") && lines[2].contains(",libero-object,1,1,100.00,"), "{text}");
        let foreign = tmp.path().join("foreign.csv");
        std::fs::write(&foreign, "a,b\n1,2\n").unwrap();
        let err = update_history(&foreign, &build(&args(&a, None)).unwrap()).unwrap_err().to_string();
        assert!(err.contains("not a geopredict-eval history"), "{err}");
        assert_eq!(std::fs::read_to_string(&foreign).unwrap(), "a,b\n1,2\n", "left as it was");
    }
}
