//! What a worker delivers, checked against the scene's geometry: images upright, depth in
//! metres, camera matrices that project the arm's keypoints onto the arm.

mod common;

use geopredict_envs::messages::{CameraObs, Observation, Rendering};
use geopredict_harness::protocol::plan::{plan_episodes, reset_request};
use geopredict_harness::protocol::{resolve_suites, Protocol};

/// Observation after openpi's reset and wait steps on libero_spatial task 0, init state 0.
fn first_observation() -> Observation {
    let protocol = Protocol::load("openpi").unwrap();
    let suites = resolve_suites("libero-spatial").unwrap();
    let plan = plan_episodes(&protocol, &suites, Some(&[0]), 0..1, None).unwrap();
    common::reset_observations(&[reset_request(&protocol, &plan[0], None, Rendering::RGBD)]).remove(0)
}

fn depth_at(cam: &CameraObs, row: usize, col: usize) -> f64 {
    cam.depth_m[row * cam.width + col] as f64
}

/// World z of every pixel, back-projected through the reported intrinsics and extrinsics
/// (OpenCV camera frame: x right, y down, z forward; pixel centres at +0.5). `flip` reads the
/// depth image upside down, to show what a wrong orientation would give.
fn world_heights(cam: &CameraObs, flip: bool) -> Vec<f64> {
    let k = cam.intrinsics;
    let t = cam.cam_to_world;
    let mut out = Vec::with_capacity(cam.height * cam.width);
    for r in 0..cam.height {
        for c in 0..cam.width {
            let d = depth_at(cam, if flip { cam.height - 1 - r } else { r }, c);
            let x = (c as f64 + 0.5 - k[0][2]) / k[0][0] * d;
            let y = (r as f64 + 0.5 - k[1][2]) / k[1][1] * d;
            out.push(t[2][0] * x + t[2][1] * y + t[2][2] * d + t[2][3]);
        }
    }
    out
}

/// The most common 1 cm bin of `zs`: (bin start, fraction of values in it).
fn mode_1cm(zs: &[f64]) -> (f64, f64) {
    let mut bins = std::collections::BTreeMap::new();
    for z in zs {
        *bins.entry((z * 100.0).floor() as i64).or_insert(0usize) += 1;
    }
    let (bin, n) = bins.into_iter().max_by_key(|&(_, n)| n).unwrap();
    (bin as f64 / 100.0, n as f64 / zs.len() as f64)
}

/// Correlation of RGB and depth gradient magnitudes; `flip_rgb` pairs depth with the RGB upside down.
fn edge_correlation(cam: &CameraObs, flip_rgb: bool) -> f64 {
    let (h, w) = (cam.height, cam.width);
    let gray = |r: usize, c: usize| {
        let r = if flip_rgb { h - 1 - r } else { r };
        let i = (r * w + c) * 3;
        cam.rgb[i..i + 3].iter().map(|&v| v as f64).sum::<f64>() / 3.0
    };
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for r in 0..h - 1 {
        for c in 0..w - 1 {
            a.push(((gray(r + 1, c) - gray(r, c)).powi(2) + (gray(r, c + 1) - gray(r, c)).powi(2)).sqrt());
            let d = |r, c| depth_at(cam, r, c);
            b.push(((d(r + 1, c) - d(r, c)).powi(2) + (d(r, c + 1) - d(r, c)).powi(2)).sqrt());
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (ma, mb) = (mean(&a), mean(&b));
    let cov: f64 = a.iter().zip(&b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    cov / (va * vb).sqrt()
}

#[test]
fn observation_is_upright_metric_and_geometrically_consistent() {
    let obs = first_observation();
    let names: Vec<&str> = obs.cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["agentview", "robot0_eye_in_hand"]);
    for cam in &obs.cameras {
        assert_eq!((cam.height, cam.width), (256, 256), "openpi renders 256x256");
        assert_eq!(cam.rgb.len(), 256 * 256 * 3);
        assert_eq!(cam.depth_m.len(), 256 * 256);

        // Metric depth within the scene: nothing nearer than the wrist camera's fingers, nothing
        // beyond the room.
        let (lo, hi) = cam.depth_m.iter().fold((f32::MAX, f32::MIN), |(lo, hi), &d| (lo.min(d), hi.max(d)));
        assert!(lo.is_finite() && lo > 0.02 && hi < 10.0, "{}: depth range {lo}..{hi} m", cam.name);

        // Upright depth + the reported K and camera-to-world put a large share of the pixels on
        // one horizontal plane, the table top (~0.9 m in LIBERO's world frame). Read upside down,
        // the same pixels scatter.
        let (z, frac) = mode_1cm(&world_heights(cam, false));
        assert!((0.8..1.0).contains(&z) && frac > 0.3, "{}: table plane at {z} m holds {frac} of pixels", cam.name);
        let (_, frac_flipped) = mode_1cm(&world_heights(cam, true));
        assert!(frac_flipped < frac / 2.0, "{}: flipped depth still planar ({frac_flipped} vs {frac})", cam.name);

        // RGB has the depth image's orientation: their edges coincide upright, not flipped.
        let (up, flipped) = (edge_correlation(cam, false), edge_correlation(cam, true));
        assert!(up > 0.1 && up > flipped + 0.1, "{}: rgb/depth edge correlation {up} upright, {flipped} flipped", cam.name);
    }

    // Keypoints (7 joints + end effector) projected with the reported matrices land on the
    // arm: near the projected pixel, the nearest surface above the table top is at the
    // keypoint's own camera depth. (A window, because the end-effector point sits between the
    // open fingers; above the table, so that a wrong projection cannot land on the table.)
    let mut checked = 0;
    for cam in &obs.cameras {
        let t = cam.cam_to_world;
        let k = cam.intrinsics;
        let heights = world_heights(cam, false);
        let (table_z, _) = mode_1cm(&heights);
        for p in &obs.keypoints {
            // world → camera: R^T (p - t)
            let d = [p[0] - t[0][3], p[1] - t[1][3], p[2] - t[2][3]];
            let pc: Vec<f64> = (0..3).map(|j| (0..3).map(|i| t[i][j] * d[i]).sum()).collect();
            if pc[2] < 0.05 {
                continue; // behind or at the camera
            }
            let col = k[0][0] * pc[0] / pc[2] + k[0][2];
            let row = k[1][1] * pc[1] / pc[2] + k[1][2];
            if !(0.0..cam.width as f64).contains(&col) || !(0.0..cam.height as f64).contains(&row) {
                continue;
            }
            let (r0, c0) = (row as i64, col as i64);
            let mut nearest = f64::MAX;
            for r in (r0 - 15).max(0)..=(r0 + 15).min(cam.height as i64 - 1) {
                for c in (c0 - 15).max(0)..=(c0 + 15).min(cam.width as i64 - 1) {
                    let (r, c) = (r as usize, c as usize);
                    if heights[r * cam.width + c] > table_z + 0.05 {
                        nearest = nearest.min(depth_at(cam, r, c));
                    }
                }
            }
            assert!(
                (nearest - pc[2]).abs() < 0.1,
                "{}: keypoint {p:?} at depth {} projects to ({row:.0}, {col:.0}) but the nearest surface above the table is at {nearest}",
                cam.name,
                pc[2]
            );
            checked += 1;
        }
    }
    assert!(checked >= 2, "the end effector is in view of both cameras ({checked} keypoints checked)");
    // The end-effector keypoint is the reported eef position.
    assert_eq!(obs.keypoints[7], obs.eef_pos);
}
