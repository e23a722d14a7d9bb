//! `--shard i/n`: a deterministic part of the episode plan, for splitting one benchmark over
//! machines. Shards are contiguous stretches of the plan cut at equal expected cost (policy
//! steps plus wait steps), moved to a task boundary when one is near, so a task's episodes stay
//! together and each shard pays an env build once per task. `merge` puts the shards back.

use anyhow::{bail, Context, Result};

use crate::protocol::plan::EpisodePlan;
use crate::results::records::{EpisodeKey, ShardInfo};

/// Which shard of how many (`index` counts from 1, as `--shard 1/2` reads).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl std::str::FromStr for Shard {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        let (i, n) = s.split_once('/').with_context(|| format!("--shard {s:?}: expected I/N, e.g. 1/4 (shards count from 1)"))?;
        let (index, count): (usize, usize) = match (i.trim().parse(), n.trim().parse()) {
            (Ok(i), Ok(n)) => (i, n),
            _ => bail!("--shard {s:?}: expected I/N with whole numbers, e.g. 1/4"),
        };
        if count == 0 || index == 0 || index > count {
            bail!("--shard {s}: I must be 1..N (shards count from 1), e.g. 1/{}", count.max(1));
        }
        Ok(Shard { index, count })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

pub fn key(e: &EpisodePlan) -> EpisodeKey {
    (e.env.benchmark.clone(), e.env.task_index, e.init_state_index)
}

/// sha256 (12 hex) of a list of episode keys.
pub fn keys_sha(keys: &[EpisodeKey]) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    for (b, t, i) in keys {
        h.update(format!("{b}/{t}/{i}\n").as_bytes());
    }
    h.finalize().iter().take(6).map(|b| format!("{b:02x}")).collect()
}

/// Where each shard starts in `costs` (an episode's expected cost, in plan order), with the
/// end as the last entry: `count + 1` offsets. Each cut sits at the episode boundary nearest
/// to an equal share, or at a task boundary within a tenth of a share of it.
fn cut_points(costs: &[f64], task_starts: &[bool], count: usize) -> Vec<usize> {
    let total: f64 = costs.iter().sum();
    let share = total / count as f64;
    // before[i]: cost of the episodes before episode i.
    let mut before = Vec::with_capacity(costs.len() + 1);
    let mut acc = 0.0;
    before.push(0.0);
    for c in costs {
        acc += c;
        before.push(acc);
    }
    let mut cuts = vec![0];
    for k in 1..count {
        let target = share * k as f64;
        let nearest = |ok: &dyn Fn(usize) -> bool| {
            (0..=costs.len())
                .filter(|&i| ok(i))
                .min_by(|&a, &b| (before[a] - target).abs().total_cmp(&(before[b] - target).abs()))
        };
        let boundary = nearest(&|i| i == costs.len() || task_starts[i]);
        let any = nearest(&|_| true).unwrap_or(0);
        let cut = match boundary {
            Some(b) if (before[b] - target).abs() <= 0.1 * share => b,
            _ => any,
        };
        cuts.push(cut.max(*cuts.last().unwrap()));
    }
    cuts.push(costs.len());
    cuts
}

/// The part of `plan` that `shard` runs, and what its run.json records. Expected cost of an
/// episode: its step limit plus the wait steps (a failing policy runs to the limit).
pub fn select(plan: Vec<EpisodePlan>, shard: Shard, wait_steps: usize) -> Result<(Vec<EpisodePlan>, ShardInfo)> {
    if shard.count > plan.len() {
        bail!("--shard {shard}: the plan has only {} episodes; use at most {} shards", plan.len(), plan.len());
    }
    let costs: Vec<f64> = plan.iter().map(|e| (e.max_steps + wait_steps) as f64).collect();
    let task_starts: Vec<bool> =
        (0..plan.len()).map(|i| i == 0 || (plan[i].env.benchmark.as_str(), plan[i].env.task_index) != (plan[i - 1].env.benchmark.as_str(), plan[i - 1].env.task_index)).collect();
    let cuts = cut_points(&costs, &task_starts, shard.count);
    let all: Vec<EpisodeKey> = plan.iter().map(key).collect();
    let (start, end) = (cuts[shard.index - 1], cuts[shard.index]);
    let part: Vec<EpisodePlan> = plan.into_iter().skip(start).take(end - start).collect();
    if part.is_empty() {
        bail!("--shard {shard}: this shard has no episodes (the plan's {} episodes fit fewer shards); use fewer shards", all.len());
    }
    let info = ShardInfo { index: shard.index, count: shard.count, plan_episodes: all.len(), plan_sha: keys_sha(&all), keys: all[start..end].to_vec() };
    Ok((part, info))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::{resolve_suites, Protocol};

    fn plan(suite: &str, tasks: &[usize], trials: usize) -> Vec<EpisodePlan> {
        let p = Protocol::load("openpi").unwrap();
        crate::protocol::plan::plan_episodes(&p, &resolve_suites(suite).unwrap(), Some(tasks), 0..trials, None).unwrap()
    }

    #[test]
    fn parses_i_of_n_and_refuses_the_rest() {
        assert_eq!("2/3".parse::<Shard>().unwrap(), Shard { index: 2, count: 3 });
        for bad in ["0/2", "3/2", "1/0", "1", "a/b", "1/2/3"] {
            let err = bad.parse::<Shard>().unwrap_err().to_string();
            assert!(err.starts_with("--shard"), "{bad}: {err}");
        }
    }

    #[test]
    fn shards_cover_the_plan_once_in_order() {
        let full = plan("libero", &[0, 1, 2], 7);
        let keys: Vec<EpisodeKey> = full.iter().map(key).collect();
        for n in 1..=5 {
            let mut joined = Vec::new();
            for i in 1..=n {
                let (part, info) = select(full.clone(), Shard { index: i, count: n }, 10).unwrap();
                assert_eq!(part.iter().map(key).collect::<Vec<_>>(), info.keys);
                assert_eq!((info.plan_episodes, info.plan_sha.clone()), (keys.len(), keys_sha(&keys)));
                joined.extend(info.keys);
            }
            assert_eq!(joined, keys, "{n} shards");
        }
    }

    #[test]
    fn cuts_balance_expected_steps_and_keep_tasks_whole() {
        // libero: 4 suites x 10 tasks; libero_10's tasks are ~2x longer (520 vs 220-300 steps).
        let full = plan("libero", &(0..10).collect::<Vec<_>>(), 50);
        let cost = |p: &[EpisodePlan]| p.iter().map(|e| e.max_steps + 10).sum::<usize>() as f64;
        let total = cost(&full);
        for n in [2, 3, 4, 7] {
            let mut split_tasks = 0;
            for i in 1..=n {
                let (part, _) = select(full.clone(), Shard { index: i, count: n }, 10).unwrap();
                let share = cost(&part) / (total / n as f64);
                // Each of a shard's two cuts moves at most a tenth of a share to a task boundary.
                assert!((0.8 - 1e-9..=1.2 + 1e-9).contains(&share), "shard {i}/{n} holds {share:.3} of a share");
                // A shard starts at a task's first episode (tasks are many here).
                split_tasks += usize::from(part[0].init_state_index != 0);
            }
            assert_eq!(split_tasks, 0, "{n} shards cut inside a task");
        }
        // One task over two shards: it must be cut, at its middle.
        let one = plan("libero-object", &[0], 50);
        let (a, _) = select(one.clone(), Shard { index: 1, count: 2 }, 10).unwrap();
        assert_eq!(a.len(), 25);
    }

    #[test]
    fn more_shards_than_episodes_is_refused() {
        let err = select(plan("libero-object", &[0], 2), Shard { index: 1, count: 3 }, 10).unwrap_err().to_string();
        assert!(err.contains("only 2 episodes"), "{err}");
    }
}
