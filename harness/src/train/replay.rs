//! `geopredict-eval replay`: a policy's open-loop predictions on recorded demonstrations.
//!
//! At each policy call of a recorded episode (`t = 0, replan_steps, 2·replan_steps, ...`, as
//! an evaluation calls it) the recorded frame is rebuilt as the env's [`Observation`] and goes
//! through the evaluation's own transform ([`policy_observation`], with the keypoints of the
//! earlier calls as history) and the policy; the actions an evaluation would execute (the
//! chunk's first `replan_steps`) are compared with the expert's recorded labels. Small errors
//! on training episodes beside closed-loop failures point at compounding drift; large ones at
//! the model (underfitting) or at a mismatch between what training and evaluation feed.

use crate::dataset::{episode_path, read_info, Episode};
use crate::protocol::Protocol;
use crate::protocol::transform::{policy_observation, state};
use anyhow::{ensure, Context, Result};
use clap::Args;
use geopredict_envs::messages::{CameraObs, Observation};
use std::io::Write;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// `pi0`, `geopredict` (with --checkpoint) or `zero`.
    #[arg(long, default_value = "geopredict")]
    pub policy: String,
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// SentencePiece model, when the checkpoint has none.
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
    /// Dataset folders (`record` / `import-libero` output).
    #[arg(long, required = true, num_args = 1..)]
    pub data: Vec<PathBuf>,
    /// Init states to replay (`all`, `0-3`, `40,41`).
    #[arg(long, default_value = "all")]
    pub init: String,
    /// The protocol whose transform and replanning evaluation uses (the checkpoint's training protocol).
    #[arg(long, default_value = "openpi")]
    pub protocol: String,
    /// Also write one CSV row per executed step: episode, policy call's step, step, predicted
    /// and recorded label per action dimension.
    #[arg(long)]
    pub csv: Option<PathBuf>,
}

/// Open-loop error of one episode's executed actions.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeReplay {
    pub key: String,
    pub calls: usize,
    /// Mean absolute error per action dimension over the executed steps (action units).
    pub mae: Vec<f64>,
    /// Fraction of executed steps whose gripper command has the label's sign.
    pub gripper_agree: f64,
}

/// The recorded frame `t` as the env reported it.
fn observation_at(ep: &Episode, t: usize) -> Observation {
    let cameras = ep
        .cameras
        .iter()
        .map(|c| {
            let px = c.height * c.width;
            CameraObs {
                name: c.name.clone(),
                height: c.height,
                width: c.width,
                rgb: c.rgb[t * px * 3..(t + 1) * px * 3].to_vec(),
                depth_m: c.depth_m[t * px..(t + 1) * px].to_vec(),
                intrinsics: c.intrinsics,
                cam_to_world: c.cam_to_world[t],
            }
        })
        .collect();
    Observation {
        cameras,
        eef_pos: ep.eef_pos[t],
        eef_quat_xyzw: ep.eef_quat_xyzw[t],
        gripper_qpos: ep.gripper_qpos[t],
        joint_pos: ep.joint_pos[t],
        keypoints: ep.keypoints[t],
        sim_state: ep.sim_state[t].clone(),
    }
}

pub fn run(args: &ReplayArgs) -> Result<Vec<EpisodeReplay>> {
    let protocol = Protocol::load(&args.protocol)?;
    let init = crate::protocol::selection::parse_tasks(&args.init, usize::MAX).context("--init")?;
    let mut policy = crate::policies::load_policy(&args.policy, args.checkpoint.as_deref(), args.tokenizer.as_deref(), false, false, 1.0)?;
    let replan = protocol.replan_steps;
    let mut csv = match &args.csv {
        Some(p) => {
            let mut f = std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?;
            let cols: Vec<String> = (0..7).map(|d| format!("pred_{d}")).chain((0..7).map(|d| format!("label_{d}"))).collect();
            writeln!(f, "episode,call_t,t,{}", cols.join(","))?;
            Some(f)
        }
        None => None,
    };
    let mut out = Vec::new();
    for dir in &args.data {
        let info = read_info(dir)?;
        ensure!(info.state_layout == protocol.state, "{} records state {:?} but protocol {} feeds {:?}", dir.display(), info.state_layout, protocol.name, protocol.state);
        for meta in info.episodes.iter().filter(|m| init.as_ref().is_none_or(|l| l.contains(&m.init_state_index))) {
            let ep = Episode::load(&episode_path(dir, meta))?;
            let n = ep.steps();
            let (mut err, mut steps, mut agree, mut calls) = (vec![0f64; 7], 0usize, 0usize, 0usize);
            let mut history = Vec::new();
            for t in (0..n).step_by(replan) {
                let obs = observation_at(&ep, t);
                // The recorded state must be what the protocol computes from the frame.
                ensure!(state(protocol.state, &obs) == ep.state[t], "{}: recorded state at t={t} differs from the protocol's", meta.key);
                let seed = (meta.init_state_index as u64) << 32 | calls as u64;
                let po = policy_observation(&protocol, &obs, &meta.instruction, seed, &history);
                let chunk = policy.infer(std::slice::from_ref(&po))?.remove(0).actions;
                for k in 0..replan.min(n - t) {
                    let label = ep.action_label[t + k];
                    for d in 0..7 {
                        err[d] += (chunk[k][d] - label[d]).abs() as f64;
                    }
                    agree += usize::from((chunk[k][6] > 0.0) == (label[6] > 0.0));
                    steps += 1;
                    if let Some(f) = csv.as_mut() {
                        let vals: Vec<String> = chunk[k][..7].iter().chain(label.iter()).map(|v| format!("{v:.4}")).collect();
                        writeln!(f, "{},{t},{},{}", meta.key, t + k, vals.join(","))?;
                    }
                }
                history.push(po.keypoints);
                calls += 1;
            }
            let r = EpisodeReplay { key: meta.key.clone(), calls, mae: err.iter().map(|e| e / steps as f64).collect(), gripper_agree: agree as f64 / steps as f64 };
            eprintln!("{}: {} calls, mean |error| per dim [{}], gripper sign {:.1} %", r.key, r.calls, r.mae.iter().map(|v| format!("{v:.3}")).collect::<Vec<_>>().join(", "), 100.0 * r.gripper_agree);
            out.push(r);
        }
    }
    ensure!(!out.is_empty(), "no episodes with init states {} in {:?}", args.init, args.data);
    Ok(out)
}
