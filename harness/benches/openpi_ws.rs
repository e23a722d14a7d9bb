//! openpi websocket overhead: `cargo bench -p geopredict-harness --bench openpi_ws [-- CHECKPOINT]`.
//!
//! 1. Per-request latency of the policy in-process against the same policy behind `serve` on
//!    127.0.0.1 (one client): the difference is the protocol's round-trip overhead.
//! 2. Requests/s with 2 and 4 concurrent clients, batching off (`--max-batch 1`) and on (8).
//!
//! Default policy: the shipped GeoPredict-small checkpoint; observations are LIBERO-sized
//! (two 224x224 images, 8-D state, 8 keypoints, 8 steps of history).

use std::net::TcpListener;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use geopredict_harness::openpi_ws::client::{ClientSettings, RemotePolicy};
use geopredict_harness::openpi_ws::server::{serve, ServeSettings};
use geopredict_harness::policies::load_policy;
use geopredict_policy::{Policy, PolicyImage, PolicyObservation};

fn observation(seed: u64) -> PolicyObservation {
    let image = |key: &str, salt: u64| PolicyImage {
        key: key.into(),
        height: 224,
        width: 224,
        rgb: (0..224 * 224 * 3).map(|i| ((i as u64 * 2_654_435_761 + salt) >> 7) as u8).collect(),
    };
    PolicyObservation {
        images: vec![image("base_0_rgb", 1), image("left_wrist_0_rgb", 2)],
        state: vec![0.0, 0.0, 1.2, 3.1, 0.0, 0.0, 0.04, -0.04],
        prompt: "pick up the alphabet soup and place it in the basket".into(),
        keypoints: vec![[0.1, 0.0, 1.0]; 8],
        keypoint_history: vec![vec![[0.1, 0.0, 1.0]; 8]; 8],
        cameras: Vec::new(),
        noise_seed: seed,
    }
}

fn median_ms(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// Median ms of `n` single-observation calls (after one warm-up).
fn latency(policy: &mut dyn Policy, n: usize) -> f64 {
    policy.infer(&[observation(0)]).unwrap();
    median_ms((0..n).map(|i| {
        let t = Instant::now();
        policy.infer(&[observation(i as u64)]).unwrap();
        t.elapsed().as_secs_f64() * 1e3
    }).collect())
}

/// Starts a server for `policy` on a free port; it runs until the process exits.
fn start_server(policy: Box<dyn Policy>, max_batch: usize) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("ws://{}", listener.local_addr().unwrap());
    let settings = ServeSettings {
        max_batch,
        batch_wait: Duration::from_millis(5),
        metadata: rmpv::Value::Map(vec![]),
        needs_keypoints: true,
        api_key: None,
        max_connections: 64,
        idle_timeout: Duration::from_secs(300),
        max_message_bytes: 16 << 20,
    };
    std::thread::spawn(move || serve(policy, listener, settings));
    url
}

fn client(url: &str) -> RemotePolicy {
    RemotePolicy::connect(ClientSettings { url: url.into(), api_key: None, request_timeout: Duration::from_secs(60), connect_wait: Duration::from_secs(10) }).unwrap()
}

/// Requests/s of `clients` concurrent connections sending `per_client` requests each.
fn throughput(url: &str, clients: usize, per_client: usize) -> f64 {
    let mut conns: Vec<RemotePolicy> = (0..clients).map(|_| client(url)).collect();
    for c in &mut conns {
        c.infer(&[observation(0)]).unwrap();
    }
    let start = Instant::now();
    let handles: Vec<_> = conns
        .into_iter()
        .enumerate()
        .map(|(k, mut c)| std::thread::spawn(move || (0..per_client).for_each(|i| drop(c.infer(&[observation((k * 1000 + i) as u64)]).unwrap()))))
        .collect();
    handles.into_iter().for_each(|h| h.join().unwrap());
    (clients * per_client) as f64 / start.elapsed().as_secs_f64()
}

fn main() {
    let root = geopredict_envs::pyenv::project_root();
    let ckpt = std::env::args().skip(1).find(|a| !a.starts_with("--")).map(PathBuf::from).unwrap_or_else(|| root.join("checkpoints/geopredict-small-libero-object"));
    let load = || load_policy("geopredict", Some(&ckpt), None, false, false, 1.0).unwrap();
    let reps = 30;
    println!("policy: geopredict {}", ckpt.display());

    let mut local = load();
    let in_process = latency(local.as_mut(), reps);
    let url = start_server(load(), 1);
    let mut remote = client(&url);
    let through_ws = latency(&mut remote, reps);
    println!("one client, median of {reps}: in-process {in_process:.2} ms, through serve {through_ws:.2} ms, overhead {:.2} ms", through_ws - in_process);

    println!("| clients | max-batch 1 (req/s) | max-batch 8 (req/s) |");
    println!("|---:|---:|---:|");
    for clients in [1, 2, 4] {
        let off = throughput(&start_server(load(), 1), clients, reps);
        let on = throughput(&start_server(load(), 8), clients, reps);
        println!("| {clients} | {off:.1} | {on:.1} |");
    }
}
