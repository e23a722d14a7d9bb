//! openpi's websocket policy protocol (`openpi-client` on PyPI), both ways: [`client`] makes a
//! remote policy server (`--policy ws://HOST:PORT`) a [`Policy`](geopredict_policy::Policy),
//! [`server`] serves our policies to any openpi client (`geopredict-eval serve`).
//!
//! On connect the server sends one msgpack frame of metadata; then strict request/response:
//! an observation map in, `{"actions": [H, D] array, "server_timing": {..}}` out. A server
//! error is a text frame with the message, then close code 1011.

pub mod client;
pub mod server;
pub mod wire;

use anyhow::{Context, Result};
use geopredict_policy::{PolicyImage, PolicyObservation, PolicyOutput};
use rmpv::Value;

use wire::{as_ndarray, as_u64, get, ndarray, npgeneric_u64, NdArray};

/// openpi's LIBERO client keys for pi0's two cameras (examples/libero/main.py).
pub const IMAGE_KEYS: [(&str, &str); 2] = [("base_0_rgb", "observation/image"), ("left_wrist_0_rgb", "observation/wrist_image")];
pub const STATE_KEY: &str = "observation/state";
pub const PROMPT_KEY: &str = "prompt";
/// Sent by this harness's client besides openpi's keys, which openpi's LIBERO input transform
/// does not read: the request's noise seed (results independent of server and batching) and
/// GeoPredict's track-encoder input.
pub const SEED_KEY: &str = "noise_seed";
pub const KEYPOINTS_KEY: &str = "geopredict/keypoints";
pub const HISTORY_KEY: &str = "geopredict/keypoint_history";

/// Longest prompt a request may carry, in characters. LIBERO's and RoboCasa's instructions are
/// under 100; the bound keeps one request's tokenizer work small. Tokens past the model's
/// `max_token_len` are then cut, as openpi's tokenizer cuts them.
pub const MAX_PROMPT_CHARS: usize = 4096;
/// Largest image side a request may carry: any size in 1..=1024 is resized (with padding) to
/// the model's, as openpi's LIBERO client sends 224 x 224.
pub const MAX_IMAGE_SIDE: usize = 1024;

fn flat(points: &[[f32; 3]]) -> Vec<f32> {
    points.iter().flatten().copied().collect()
}

/// The request openpi's LIBERO client would send for `obs`, plus our extra keys.
pub fn request(obs: &PolicyObservation) -> Value {
    let mut map = Vec::new();
    for img in &obs.images {
        let key = IMAGE_KEYS.iter().find(|(k, _)| *k == img.key).map_or(img.key.as_str(), |(_, wire)| wire);
        map.push((Value::from(key), ndarray(&NdArray::from_u8(vec![img.height, img.width, 3], img.rgb.clone()))));
    }
    map.push((Value::from(STATE_KEY), ndarray(&NdArray::from_f32(vec![obs.state.len()], &obs.state))));
    map.push((Value::from(PROMPT_KEY), Value::from(obs.prompt.as_str())));
    map.push((Value::from(SEED_KEY), npgeneric_u64(obs.noise_seed)));
    if !obs.keypoints.is_empty() {
        map.push((Value::from(KEYPOINTS_KEY), ndarray(&NdArray::from_f32(vec![obs.keypoints.len(), 3], &flat(&obs.keypoints)))));
        let k = obs.keypoints.len();
        let history: Vec<f32> = obs.keypoint_history.iter().flat_map(|row| flat(row)).collect();
        map.push((Value::from(HISTORY_KEY), ndarray(&NdArray::from_f32(vec![obs.keypoint_history.len(), k, 3], &history))));
    }
    Value::Map(map)
}

fn points(a: &NdArray, what: &str) -> Result<Vec<[f32; 3]>> {
    anyhow::ensure!(a.shape.last() == Some(&3), "{what} must have shape [.., 3], has {:?}", a.shape);
    Ok(finite(a.to_f32().with_context(|| format!("request key {what}"))?, what)?.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

/// `values` when every one is finite; else an error naming the key and the first bad entry.
fn finite(values: Vec<f32>, key: &str) -> Result<Vec<f32>> {
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        anyhow::bail!("request key {key}: entry {i} is {} (every value must be finite)", values[i]);
    }
    Ok(values)
}

/// A request as [`request`] (or openpi's LIBERO client) writes it; `default_seed` when it
/// carries no seed.
pub fn parse_request(v: &Value, default_seed: u64) -> Result<PolicyObservation> {
    anyhow::ensure!(v.is_map(), "the request is not a map of observation keys");
    let mut images = Vec::new();
    for (key, wire_key) in IMAGE_KEYS {
        let Some(img) = get(v, wire_key) else { continue };
        let a = as_ndarray(img).with_context(|| format!("request key {wire_key}"))?;
        anyhow::ensure!(a.shape.len() == 3 && a.shape[2] == 3, "request key {wire_key}: expected an [H, W, 3] uint8 image, got shape {:?}", a.shape);
        anyhow::ensure!(
            (1..=MAX_IMAGE_SIDE).contains(&a.shape[0]) && (1..=MAX_IMAGE_SIDE).contains(&a.shape[1]),
            "request key {wire_key}: a {}x{} image; each side must be 1..={MAX_IMAGE_SIDE} pixels (the policy resizes to its own size; send at most {MAX_IMAGE_SIDE} x {MAX_IMAGE_SIDE}, as openpi's LIBERO client sends 224 x 224)",
            a.shape[0],
            a.shape[1]
        );
        let rgb = a.to_u8().with_context(|| format!("request key {wire_key}"))?.to_vec();
        images.push(PolicyImage { key: key.into(), height: a.shape[0], width: a.shape[1], rgb });
    }
    anyhow::ensure!(!images.is_empty(), "the request has no image: expected {} and {}", IMAGE_KEYS[0].1, IMAGE_KEYS[1].1);
    let state = get(v, STATE_KEY).with_context(|| format!("the request has no {STATE_KEY}"))?;
    let state = finite(as_ndarray(state).and_then(|a| a.to_f32()).with_context(|| format!("request key {STATE_KEY}"))?, STATE_KEY)?;
    let prompt = get(v, PROMPT_KEY).and_then(Value::as_str).with_context(|| format!("the request has no {PROMPT_KEY} string"))?.to_string();
    let chars = prompt.chars().count();
    anyhow::ensure!(chars <= MAX_PROMPT_CHARS, "request key {PROMPT_KEY}: {chars} characters, more than the {MAX_PROMPT_CHARS} a prompt may have (send the task's instruction)");
    let noise_seed = match get(v, SEED_KEY) {
        Some(s) => as_u64(s).with_context(|| format!("request key {SEED_KEY}"))?,
        None => default_seed,
    };
    let keypoints = match get(v, KEYPOINTS_KEY) {
        Some(k) => points(&as_ndarray(k)?, KEYPOINTS_KEY)?,
        None => Vec::new(),
    };
    let keypoint_history = match get(v, HISTORY_KEY) {
        Some(h) => {
            let a = as_ndarray(h)?;
            anyhow::ensure!(a.shape.len() == 3, "{HISTORY_KEY} must have shape [T, K, 3], has {:?}", a.shape);
            points(&a, HISTORY_KEY)?.chunks(a.shape[1].max(1)).map(<[_]>::to_vec).collect()
        }
        None => Vec::new(),
    };
    Ok(PolicyObservation { images, state, prompt, keypoints, keypoint_history, cameras: Vec::new(), noise_seed })
}

/// Milliseconds a server reports with each response (openpi's `server_timing`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ServerTiming {
    pub infer_ms: f64,
    /// The previous request's whole round on the server (absent for a connection's first).
    pub prev_total_ms: Option<f64>,
}

pub fn response(out: &PolicyOutput, timing: ServerTiming) -> Value {
    let horizon = out.actions.len();
    let dim = out.actions.first().map_or(0, Vec::len);
    let actions: Vec<f32> = out.actions.iter().flatten().copied().collect();
    let mut t = vec![(Value::from("infer_ms"), Value::from(timing.infer_ms))];
    if let Some(p) = timing.prev_total_ms {
        t.push((Value::from("prev_total_ms"), Value::from(p)));
    }
    Value::Map(vec![
        (Value::from("actions"), ndarray(&NdArray::from_f32(vec![horizon, dim], &actions))),
        (Value::from("server_timing"), Value::Map(t)),
    ])
}

/// The action chunk `[H][D]` of a response; a non-finite action is an error, never a chunk.
pub fn parse_response(v: &Value) -> Result<Vec<Vec<f32>>> {
    let a = as_ndarray(get(v, "actions").context("the response has no `actions`")?).context("response key actions")?;
    anyhow::ensure!(a.shape.len() == 2 && a.shape[1] > 0, "response key actions: expected an [H, D] array, got shape {:?}", a.shape);
    let chunk: Vec<Vec<f32>> = a.to_f32()?.chunks(a.shape[1]).map(<[_]>::to_vec).collect();
    check_finite_chunk(&chunk)?;
    Ok(chunk)
}

/// Refuses a chunk holding NaN or infinity: such actions must never reach a robot or simulator.
pub fn check_finite_chunk(actions: &[Vec<f32>]) -> Result<()> {
    for (step, a) in actions.iter().enumerate() {
        if let Some(dim) = a.iter().position(|v| !v.is_finite()) {
            anyhow::bail!("the action chunk is not finite: step {step}, dimension {dim} is {}", a[dim]);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn observation() -> PolicyObservation {
        PolicyObservation {
            images: vec![
                PolicyImage { key: "base_0_rgb".into(), height: 2, width: 2, rgb: (0..12).collect() },
                PolicyImage { key: "left_wrist_0_rgb".into(), height: 2, width: 2, rgb: (12..24).collect() },
            ],
            state: vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8],
            prompt: "pick up the soup".into(),
            keypoints: vec![[1.0, 2.0, 3.0]; 8],
            keypoint_history: vec![vec![[0.5, 0.5, 0.5]; 8], vec![[0.25, 0.5, 0.75]; 8]],
            cameras: Vec::new(),
            noise_seed: 0xDEAD_BEEF_0000_0001,
        }
    }

    #[test]
    fn a_request_reads_back_as_the_observation_sent() {
        let obs = observation();
        let back = parse_request(&wire::decode(&wire::encode(&request(&obs))).unwrap(), 0).unwrap();
        assert_eq!(back, obs);
        let req = request(&obs);
        let keys: Vec<&str> = req.as_map().unwrap().iter().map(|(k, _)| k.as_str().unwrap()).collect();
        assert_eq!(&keys[..4], ["observation/image", "observation/wrist_image", "observation/state", "prompt"]);
    }

    #[test]
    fn openpis_own_keys_alone_are_enough_and_bad_requests_say_why() {
        let full = request(&observation());
        let openpi_only = Value::Map(full.as_map().unwrap().iter().filter(|(k, _)| !k.as_str().unwrap().contains("geopredict") && k.as_str() != Some(SEED_KEY)).cloned().collect());
        let obs = parse_request(&openpi_only, 42).unwrap();
        assert_eq!((obs.noise_seed, obs.keypoints.len(), obs.images.len()), (42, 0, 2));
        let no_state = Value::Map(full.as_map().unwrap().iter().filter(|(k, _)| k.as_str() != Some(STATE_KEY)).cloned().collect());
        assert!(parse_request(&no_state, 0).unwrap_err().to_string().contains("no observation/state"));
        let float_image = Value::Map(
            full.as_map()
                .unwrap()
                .iter()
                .map(|(k, v)| if k.as_str() == Some("observation/image") { (k.clone(), ndarray(&NdArray::from_f32(vec![1, 1, 3], &[0.0; 3]))) } else { (k.clone(), v.clone()) })
                .collect(),
        );
        assert!(format!("{:#}", parse_request(&float_image, 0).unwrap_err()).contains("expected a uint8 array"));
        assert!(parse_request(&Value::from(3), 0).unwrap_err().to_string().contains("not a map"));
    }

    #[test]
    fn non_finite_values_oversized_images_and_long_prompts_are_refused_by_name() {
        let mut obs = observation();
        obs.state[5] = f32::NAN;
        assert_eq!(parse_request(&request(&obs), 0).unwrap_err().to_string(), "request key observation/state: entry 5 is NaN (every value must be finite)");
        let mut obs = observation();
        obs.keypoint_history[1][2][0] = f32::INFINITY;
        assert!(format!("{:#}", parse_request(&request(&obs), 0).unwrap_err()).contains("geopredict/keypoint_history: entry 30 is inf"));
        let mut obs = observation();
        obs.images[1] = PolicyImage { key: "left_wrist_0_rgb".into(), height: 1, width: MAX_IMAGE_SIDE + 1, rgb: vec![0; (MAX_IMAGE_SIDE + 1) * 3] };
        assert!(parse_request(&request(&obs), 0).unwrap_err().to_string().contains("observation/wrist_image: a 1x1025 image"));
        let mut obs = observation();
        obs.prompt = "é".repeat(MAX_PROMPT_CHARS);
        assert!(parse_request(&request(&obs), 0).is_ok(), "the limit counts characters, not bytes");
        obs.prompt.push('x');
        assert!(parse_request(&request(&obs), 0).unwrap_err().to_string().contains("4097 characters"));
    }

    #[test]
    fn a_non_finite_chunk_is_an_error_never_actions() {
        let mut out = PolicyOutput { actions: vec![vec![0.5; 7]; 3], predictions: None };
        out.actions[2][4] = f32::NEG_INFINITY;
        let v = wire::decode(&wire::encode(&response(&out, ServerTiming::default()))).unwrap();
        assert_eq!(parse_response(&v).unwrap_err().to_string(), "the action chunk is not finite: step 2, dimension 4 is -inf");
    }

    #[test]
    fn responses_carry_the_chunk_and_timing() {
        let out = PolicyOutput { actions: vec![vec![0.5; 7]; 3], predictions: None };
        let v = wire::decode(&wire::encode(&response(&out, ServerTiming { infer_ms: 2.5, prev_total_ms: Some(4.0) }))).unwrap();
        assert_eq!(parse_response(&v).unwrap(), out.actions);
        assert_eq!(get(get(&v, "server_timing").unwrap(), "prev_total_ms").and_then(Value::as_f64), Some(4.0));
    }
}
