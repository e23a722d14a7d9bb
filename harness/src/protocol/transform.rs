//! The protocol's transform from an env [`Observation`] to what the policy is fed: camera
//! images (orientation, resize-with-pad) and the state vector. Defined once, here.

use geopredict_envs::messages::{CameraObs, Observation};
use geopredict_policy::{CameraGeometry, PolicyImage, PolicyObservation};

use crate::protocol::{ImageTransform, Protocol, StateLayout};

/// Builds the policy's view of one observation; `keypoint_history` holds the keypoints of
/// the episode's earlier policy calls.
pub fn policy_observation(p: &Protocol, obs: &Observation, prompt: &str, noise_seed: u64, keypoint_history: &[Vec<[f32; 3]>]) -> PolicyObservation {
    let images = obs
        .cameras
        .iter()
        .filter_map(|cam| {
            let key = p.policy_cameras.get(&cam.name)?;
            let (h, w, rgb) = oriented(p.image_transform, cam);
            let (h, w, rgb) = resize_with_pad(&rgb, h, w, p.policy_image_size, p.policy_image_size);
            Some(PolicyImage { key: key.clone(), height: h, width: w, rgb })
        })
        .collect();
    let cameras = obs
        .cameras
        .iter()
        .map(|c| CameraGeometry {
            name: c.name.clone(),
            height: c.height,
            width: c.width,
            intrinsics: c.intrinsics.map(|r| r.map(|v| v as f32)),
            cam_to_world: c.cam_to_world.map(|r| r.map(|v| v as f32)),
        })
        .collect();
    PolicyObservation {
        images,
        state: state(p.state, obs),
        prompt: prompt.to_string(),
        keypoints: policy_keypoints(obs),
        keypoint_history: keypoint_history.to_vec(),
        cameras,
        noise_seed,
    }
}

/// The observation's keypoints as the policy reads them (and its history keeps them).
pub fn policy_keypoints(obs: &Observation) -> Vec<[f32; 3]> {
    obs.keypoints.iter().map(|k| k.map(|v| v as f32)).collect()
}

/// Applies the image transform to an upright camera image. Protocols name transforms of the
/// raw OpenGL frame, which is the upright image with its rows reversed.
pub fn oriented(t: ImageTransform, cam: &CameraObs) -> (usize, usize, Vec<u8>) {
    oriented_rgb(t, cam.height, cam.width, &cam.rgb)
}

/// [`oriented`] of an upright `h x w` RGB image (training reads recorded frames through it).
pub fn oriented_rgb(t: ImageTransform, h: usize, w: usize, rgb: &[u8]) -> (usize, usize, Vec<u8>) {
    let mut out = Vec::with_capacity(rgb.len());
    match t {
        // raw = upright[::-1]
        ImageTransform::None => {
            for r in (0..h).rev() {
                out.extend_from_slice(&rgb[r * w * 3..(r + 1) * w * 3]);
            }
        }
        // raw[::-1, ::-1] = upright[:, ::-1]
        ImageTransform::Rotate180 => {
            for r in 0..h {
                for c in (0..w).rev() {
                    let i = (r * w + c) * 3;
                    out.extend_from_slice(&rgb[i..i + 3]);
                }
            }
        }
    }
    (h, w, out)
}

/// robosuite's `quat2axisangle` (x, y, z, w), as openpi's client calls it: no antipodal fix.
pub fn quat2axisangle(q: [f64; 4]) -> [f64; 3] {
    let w = q[3].clamp(-1.0, 1.0);
    let den = (1.0 - w * w).sqrt();
    // math.isclose(den, 0.0) with default tolerances is true only for den == 0.0.
    if den == 0.0 {
        return [0.0; 3];
    }
    let angle = 2.0 * w.acos();
    [q[0] * angle / den, q[1] * angle / den, q[2] * angle / den]
}

pub fn state(layout: StateLayout, obs: &Observation) -> Vec<f32> {
    let v: Vec<f64> = match layout {
        StateLayout::EefPosAxisangleGripper => {
            let aa = quat2axisangle(obs.eef_quat_xyzw);
            obs.eef_pos.iter().chain(aa.iter()).chain(obs.gripper_qpos.iter()).copied().collect()
        }
        StateLayout::JointPosGripper => obs.joint_pos.iter().chain(obs.gripper_qpos.iter()).copied().collect(),
    };
    v.into_iter().map(|x| x as f32).collect()
}

/// openpi's `image_tools.resize_with_pad`: keep the aspect ratio, PIL bilinear resize, paste
/// centred on a zero image. Returns the input unchanged when it already has the target size.
pub fn resize_with_pad(rgb: &[u8], h: usize, w: usize, out_h: usize, out_w: usize) -> (usize, usize, Vec<u8>) {
    if (h, w) == (out_h, out_w) {
        return (h, w, rgb.to_vec());
    }
    // Same float arithmetic as the Python: ratio = max(w/W, h/H); int(h/ratio) truncates.
    let ratio = (w as f64 / out_w as f64).max(h as f64 / out_h as f64);
    let rh = (h as f64 / ratio) as usize;
    let rw = (w as f64 / ratio) as usize;
    let resized = pil_resize_bilinear(rgb, h, w, rh, rw);
    let pad_h = ((out_h as f64 - rh as f64) / 2.0).max(0.0) as usize;
    let pad_w = ((out_w as f64 - rw as f64) / 2.0).max(0.0) as usize;
    let mut out = vec![0u8; out_h * out_w * 3];
    for r in 0..rh {
        let dst = ((r + pad_h) * out_w + pad_w) * 3;
        out[dst..dst + rw * 3].copy_from_slice(&resized[r * rw * 3..(r + 1) * rw * 3]);
    }
    (out_h, out_w, out)
}

/// Pillow's `Image.resize(..., BILINEAR)` for 8-bit RGB, bit for bit: a separable triangle
/// filter whose support widens with the downscale factor (antialiasing), 22-bit fixed-point
/// coefficients, horizontal pass first, rounding and clipping to u8 after each pass.
pub fn pil_resize_bilinear(rgb: &[u8], h: usize, w: usize, out_h: usize, out_w: usize) -> Vec<u8> {
    let horizontal = if out_w != w {
        let coeffs = pil_coeffs(w, out_w);
        let mut tmp = vec![0u8; h * out_w * 3];
        for y in 0..h {
            for (x, (start, k)) in coeffs.iter().enumerate() {
                for ch in 0..3 {
                    let mut acc: i64 = 1 << (PRECISION_BITS - 1);
                    for (i, kv) in k.iter().enumerate() {
                        acc += rgb[(y * w + start + i) * 3 + ch] as i64 * *kv as i64;
                    }
                    tmp[(y * out_w + x) * 3 + ch] = clip8(acc);
                }
            }
        }
        tmp
    } else {
        rgb.to_vec()
    };
    if out_h == h {
        return horizontal;
    }
    let coeffs = pil_coeffs(h, out_h);
    let mut out = vec![0u8; out_h * out_w * 3];
    for (y, (start, k)) in coeffs.iter().enumerate() {
        for x in 0..out_w {
            for ch in 0..3 {
                let mut acc: i64 = 1 << (PRECISION_BITS - 1);
                for (i, kv) in k.iter().enumerate() {
                    acc += horizontal[((start + i) * out_w + x) * 3 + ch] as i64 * *kv as i64;
                }
                out[(y * out_w + x) * 3 + ch] = clip8(acc);
            }
        }
    }
    out
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

fn clip8(acc: i64) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Per output pixel: first input index and fixed-point weights (Pillow's precompute_coeffs
/// followed by normalize_coeffs_8bpc).
fn pil_coeffs(in_size: usize, out_size: usize) -> Vec<(usize, Vec<i32>)> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 1.0 * filterscale; // bilinear filter support is 1
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            let ss = 1.0 / filterscale;
            // C casts truncate toward zero; these values are >= -0.5 so clamp first.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let weights: Vec<f64> = (xmin..xmax)
                .map(|x| {
                    let t = ((x as f64 - center + 0.5) * ss).abs();
                    if t < 1.0 { 1.0 - t } else { 0.0 }
                })
                .collect();
            let total: f64 = weights.iter().sum();
            let fixed = weights
                .iter()
                .map(|wv| {
                    let v = if total != 0.0 { wv / total } else { *wv };
                    let scaled = v * (1u64 << PRECISION_BITS) as f64;
                    if v < 0.0 { (-0.5 + scaled) as i32 } else { (0.5 + scaled) as i32 }
                })
                .collect();
            (xmin, fixed)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::Protocol;

    fn camera(h: usize, w: usize) -> CameraObs {
        CameraObs {
            name: "agentview".into(),
            height: h,
            width: w,
            rgb: (0..h * w * 3).map(|i| (i % 251) as u8).collect(),
            depth_m: vec![1.0; h * w],
            intrinsics: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            cam_to_world: [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
        }
    }

    fn px(rgb: &[u8], w: usize, r: usize, c: usize) -> [u8; 3] {
        let i = (r * w + c) * 3;
        [rgb[i], rgb[i + 1], rgb[i + 2]]
    }

    #[test]
    fn rotate180_is_the_upright_image_mirrored_left_right() {
        let cam = camera(4, 5);
        let (_, _, out) = oriented(ImageTransform::Rotate180, &cam);
        // openpi: raw[::-1, ::-1]; raw[r] = upright[h-1-r]  =>  out[r][c] = upright[r][w-1-c]
        for r in 0..4 {
            for c in 0..5 {
                assert_eq!(px(&out, 5, r, c), px(&cam.rgb, 5, r, 4 - c));
            }
        }
        let (_, _, raw) = oriented(ImageTransform::None, &cam);
        assert_eq!(px(&raw, 5, 0, 0), px(&cam.rgb, 5, 3, 0));
    }

    #[test]
    fn axis_angle_matches_robosuite_values() {
        // identity
        assert_eq!(quat2axisangle([0.0, 0.0, 0.0, 1.0]), [0.0; 3]);
        // 90 degrees about z: (0, 0, sin 45, cos 45) -> (0, 0, pi/2)
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let aa = quat2axisangle([0.0, 0.0, s, s]);
        assert!((aa[2] - std::f64::consts::FRAC_PI_2).abs() < 1e-12 && aa[0] == 0.0);
        // No antipodal fix: w < 0 gives an angle above pi (3pi/2 here, not -pi/2), as robosuite does.
        let aa = quat2axisangle([0.0, 0.0, s, -s]);
        assert!((aa[2] - 1.5 * std::f64::consts::PI).abs() < 1e-12);
        // LIBERO's typical gripper-down quaternion (w near 0): angle near pi.
        let aa = quat2axisangle([0.9999, 0.01, 0.0, 0.0]);
        assert!((aa[0].hypot(aa[1]) - std::f64::consts::PI).abs() < 1e-3);
    }

    #[test]
    fn resize_keeps_size_when_it_already_matches() {
        let cam = camera(224, 224);
        let (h, w, out) = resize_with_pad(&cam.rgb, 224, 224, 224, 224);
        assert_eq!((h, w), (224, 224));
        assert_eq!(out, cam.rgb);
    }

    #[test]
    fn resize_pads_non_square_images_with_zeros_centred() {
        let rgb = vec![200u8; 10 * 20 * 3];
        let (h, w, out) = resize_with_pad(&rgb, 10, 20, 8, 8);
        assert_eq!((h, w), (8, 8));
        // 20 wide -> 8 wide, 10 high -> 4 high, padded 2 rows top and bottom
        assert_eq!(px(&out, 8, 0, 3), [0, 0, 0]);
        assert_eq!(px(&out, 8, 3, 3), [200, 200, 200]);
        assert_eq!(px(&out, 8, 7, 3), [0, 0, 0]);
    }

    #[test]
    fn pil_coefficients_sum_to_one_in_fixed_point() {
        for (i, o) in [(256, 224), (224, 256), (100, 7), (5, 5)] {
            for (_, k) in pil_coeffs(i, o) {
                let s: i64 = k.iter().map(|v| *v as i64).sum();
                assert!((s - (1 << PRECISION_BITS)).abs() <= k.len() as i64, "{i}->{o}: {s}");
            }
        }
    }

    #[test]
    fn openpi_state_is_eef_pos_axis_angle_gripper() {
        let obs = Observation {
            cameras: vec![camera(2, 2)],
            eef_pos: [0.1, 0.2, 0.3],
            eef_quat_xyzw: [0.0, 0.0, 0.0, 1.0],
            gripper_qpos: [0.04, -0.04],
            joint_pos: [1.0; 7],
            keypoints: [[0.0; 3]; 8],
            sim_state: Vec::new(),
        };
        let p = Protocol::load("openpi").unwrap();
        let po = policy_observation(&p, &obs, "do it", 9, &[]);
        assert_eq!(po.state, vec![0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 0.04, -0.04]);
        assert_eq!(po.images.len(), 1);
        assert_eq!((po.images[0].key.as_str(), po.images[0].height), ("base_0_rgb", 224));
        assert_eq!(state(StateLayout::JointPosGripper, &obs).len(), 9);
    }
}
