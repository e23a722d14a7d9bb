//! The Rust observation transform against the Python libraries the public clients use:
//! Pillow's bilinear resize (openpi's resize-with-pad) and robosuite's quat2axisangle.

mod common;

use geopredict_harness::protocol::transform::{quat2axisangle, resize_with_pad};

/// A deterministic image with smooth regions and hard edges (xorshift noise over gradients).
fn test_image(h: usize, w: usize, seed: u64) -> Vec<u8> {
    let mut s = seed | 1;
    let mut out = Vec::with_capacity(h * w * 3);
    for r in 0..h {
        for c in 0..w {
            for ch in 0..3 {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                let base = if (r / 16 + c / 16) % 2 == 0 { (r * 255 / h) as u64 } else { (c * 255 / w) as u64 };
                out.push(((base + (s % 64) + ch as u64 * 40) % 256) as u8);
            }
        }
    }
    out
}

#[test]
fn resize_with_pad_matches_pillow_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    // The openpi case (256 -> 224), upscaling (128 -> 224), and non-square inputs that pad.
    for (i, &(h, w)) in [(256, 256), (128, 128), (200, 300), (300, 180), (224, 224)].iter().enumerate() {
        let img = test_image(h, w, 0x9E37 + i as u64);
        let src = tmp.path().join(format!("in{i}.rgb"));
        let dst = tmp.path().join(format!("out{i}.rgb"));
        std::fs::write(&src, &img).unwrap();
        let args = [src.to_str().unwrap(), &h.to_string(), &w.to_string(), "224", "224", dst.to_str().unwrap()];
        common::python_tool("reference_transforms.py", &[&["resize"][..], &args].concat());
        let want = std::fs::read(&dst).unwrap();
        let (oh, ow, got) = resize_with_pad(&img, h, w, 224, 224);
        assert_eq!((oh, ow), (224, 224));
        let diff = got.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(diff, 0, "{h}x{w}: {diff} of {} bytes differ from Pillow", want.len());
    }
}

#[test]
fn quat2axisangle_matches_robosuite() {
    let s = std::f64::consts::FRAC_1_SQRT_2;
    let mut quats: Vec<[f64; 4]> = vec![
        [0.0, 0.0, 0.0, 1.0],
        [0.0, 0.0, 0.0, -1.0],
        [1.0, 0.0, 0.0, 0.0],
        [s, 0.0, 0.0, s],
        [0.0, -s, 0.0, -s], // negative w: no antipodal fix, the angle exceeds pi
        [0.999_999_6, 0.0, 0.0, 0.000_894_4],
    ];
    let mut x = 0.3_f64;
    for _ in 0..20 {
        let mut q = [0.0; 4];
        for v in &mut q {
            x = (x * 3.7 + 0.11).fract();
            *v = x * 2.0 - 1.0;
        }
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        quats.push(q.map(|v| v / n));
    }
    let tmp = tempfile::tempdir().unwrap();
    let (src, dst) = (tmp.path().join("q.f64"), tmp.path().join("aa.f64"));
    std::fs::write(&src, quats.iter().flatten().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
    common::python_tool("reference_transforms.py", &["axisangle", src.to_str().unwrap(), dst.to_str().unwrap()]);
    let want: Vec<f64> = std::fs::read(&dst).unwrap().chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect();
    for (q, w) in quats.iter().zip(want.chunks_exact(3)) {
        let got = quat2axisangle(*q);
        for k in 0..3 {
            assert!((got[k] - w[k]).abs() <= 1e-12, "{q:?}: {got:?} vs robosuite {w:?}");
        }
    }
}
