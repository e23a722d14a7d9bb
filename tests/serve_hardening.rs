//! `geopredict-eval serve` under hostile input and load, on 127.0.0.1 only: 10,000 generated
//! malformed requests (proptest, a fixed seed) against the real server process, each answered
//! with openpi's error path and none crashing or stalling it; then 16 clients x 200 requests,
//! every answer the chunk the same policy gives in-process, the server's memory flat. Both
//! print what they measured (`cargo test --release --test serve_hardening -- --nocapture`).

mod common;

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::bin;
use geopredict_envs::pyenv::project_root;
use geopredict_harness::openpi_ws::{parse_response, request, wire};
use geopredict_policy::{PolicyImage, PolicyObservation};
use proptest::prelude::*;
use proptest::strategy::ValueTree;
use proptest::test_runner::TestRunner;
use rmpv::Value;
use tungstenite::{Message, WebSocket};

const CHECKPOINT: &str = "checkpoints/geopredict-small-libero-object-multitask";

/// The `serve` process (GeoPredict-small, deterministic sampler), killed when dropped.
struct Server {
    child: Child,
    port: u16,
}

impl Server {
    fn start(extra: &[&str]) -> Server {
        let ckpt = project_root().join(CHECKPOINT);
        let mut child = Command::new(bin())
            .args(["serve", "--host", "127.0.0.1", "--port", "0", "--noise-scale", "0", "--checkpoint", ckpt.to_str().unwrap()])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let line = BufReader::new(child.stdout.take().unwrap()).lines().next().unwrap().unwrap();
        let marker = "on ws://127.0.0.1:";
        let rest = &line[line.find(marker).unwrap_or_else(|| panic!("{line}")) + marker.len()..];
        Server { child, port: rest.chars().take_while(char::is_ascii_digit).collect::<String>().parse().unwrap() }
    }

    /// The server's resident memory, KiB (/proc).
    fn rss_kib(&self) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).unwrap();
        let line = status.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
        line.split_whitespace().nth(1).unwrap().parse().unwrap()
    }

    fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// A connection past the metadata frame; a read past 30 s is a stall.
    fn connect(&self) -> WebSocket<TcpStream> {
        let stream = TcpStream::connect(("127.0.0.1", self.port)).unwrap();
        stream.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
        stream.set_nodelay(true).unwrap();
        let (mut ws, _) = tungstenite::client::client(format!("ws://127.0.0.1:{}", self.port), stream).unwrap();
        match ws.read().unwrap() {
            Message::Binary(_) => ws,
            other => panic!("expected the metadata frame, got {other:?}"),
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// What the server did with one request.
#[derive(Debug)]
enum Reply {
    Chunk(Vec<Vec<f32>>),
    /// openpi's error path: a text frame, then the close code.
    Refused { text: String, code: Option<u16> },
}

fn send(ws: &mut WebSocket<TcpStream>, body: Vec<u8>) -> Reply {
    ws.send(Message::Binary(body.into())).unwrap();
    loop {
        match ws.read() {
            Ok(Message::Binary(b)) => return Reply::Chunk(parse_response(&wire::decode(&b).unwrap()).unwrap()),
            Ok(Message::Text(t)) => {
                let code = loop {
                    match ws.read() {
                        Ok(Message::Close(frame)) => break frame.map(|f| u16::from(f.code)),
                        Ok(_) => continue,
                        Err(e) => panic!("no close frame after the error text {t:?}: {e}"),
                    }
                };
                return Reply::Refused { text: t.to_string(), code };
            }
            Ok(Message::Ping(_) | Message::Pong(_)) => continue,
            Ok(other) => panic!("the server answered {other:?} without an error text"),
            Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::WouldBlock || e.kind() == std::io::ErrorKind::TimedOut => {
                panic!("the server stalled: no answer within 30 s")
            }
            Err(e) => panic!("the connection failed without an error text: {e}"),
        }
    }
}

/// A LIBERO-sized observation of GeoPredict's inputs; `i` varies images, state and keypoints.
fn observation(i: u64) -> PolicyObservation {
    let image = |key: &str, salt: u64| PolicyImage {
        key: key.into(),
        height: 224,
        width: 224,
        rgb: (0..224 * 224 * 3u64).map(|p| ((p * 2_654_435_761 + salt * 97 + i * 131) >> 9) as u8).collect(),
    };
    let f = i as f32;
    let kp = |t: f32| (0..8).map(|k| [-0.2 + 0.01 * k as f32 + 0.001 * t, 0.05 * (k as f32 - 4.0), 0.9 + 0.02 * k as f32]).collect::<Vec<_>>();
    PolicyObservation {
        images: vec![image("base_0_rgb", 1), image("left_wrist_0_rgb", 2)],
        state: vec![-0.2 + 0.01 * f, 0.0, 1.1, 3.1, 0.0, -0.1, 0.04, -0.04],
        prompt: ["pick up the alphabet soup and place it in the basket", "pick up the ketchup and place it in the basket"][i as usize % 2].into(),
        keypoints: kp(f),
        keypoint_history: (0..4).map(|t| kp(f - 1.0 - t as f32)).collect(),
        cameras: Vec::new(),
        noise_seed: i,
    }
}

/// The same checkpoint in this process: what every good request must be answered with.
fn in_process(observations: &[PolicyObservation]) -> Vec<Vec<Vec<f32>>> {
    let ckpt = project_root().join(CHECKPOINT);
    let mut policy = geopredict_harness::policies::load_policy("geopredict", Some(&ckpt), None, false, false, 0.0).unwrap();
    policy.infer(observations).unwrap().into_iter().map(|o| o.actions).collect()
}

// ---- malformed requests ----

fn key() -> impl Strategy<Value = Value> {
    prop_oneof![
        prop::sample::select(vec!["observation/image", "observation/wrist_image", "observation/state", "prompt", "noise_seed", "geopredict/keypoints", "geopredict/keypoint_history"])
            .prop_map(Value::from),
        prop::sample::select(vec!["__ndarray__", "data", "dtype", "shape", "__npgeneric__"]).prop_map(|k| Value::Binary(k.as_bytes().to_vec())),
        "[a-z_/]{0,12}".prop_map(Value::from),
    ]
}

/// Any msgpack value, biased toward the keys and markers a request has.
fn value() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Nil),
        any::<bool>().prop_map(Value::Boolean),
        any::<i64>().prop_map(Value::from),
        any::<u64>().prop_map(Value::from),
        any::<f64>().prop_map(Value::F64),
        any::<f32>().prop_map(Value::F32),
        ".{0,16}".prop_map(Value::from),
        prop::collection::vec(any::<u8>(), 0..64).prop_map(Value::Binary),
    ];
    leaf.prop_recursive(4, 64, 8, |inner| {
        prop_oneof![prop::collection::vec(inner.clone(), 0..8).prop_map(Value::Array), prop::collection::vec((key(), inner), 0..8).prop_map(Value::Map),]
    })
}

/// A numpy-array map with any dtype, shape and byte count, including huge claimed shapes.
fn array() -> impl Strategy<Value = Value> {
    let dtype = prop::sample::select(vec!["|u1", "<f4", "<f8", "<f2", "<i8", "<u2", "|b1", ">f4", "", "complex128", "<U8"]);
    let dim = prop::sample::select(vec![0u64, 1, 2, 3, 7, 8, 224, 1025, 1 << 32, 1 << 40, u64::MAX]);
    (dtype, prop::collection::vec(dim, 0..5), prop::collection::vec(any::<u8>(), 0..2048)).prop_map(|(dtype, shape, data)| {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(data)),
            (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
            (Value::Binary(b"shape".to_vec()), Value::Array(shape.into_iter().map(Value::from).collect())),
        ])
    })
}

fn with_key(base: &Value, name: &str, v: Value) -> Value {
    let mut map = base.as_map().unwrap().clone();
    match map.iter_mut().find(|(k, _)| k.as_str() == Some(name)) {
        Some(entry) => entry.1 = v,
        None => map.push((Value::from(name), v)),
    }
    Value::Map(map)
}

const ARRAY_KEYS: [&str; 5] = ["observation/image", "observation/wrist_image", "observation/state", "geopredict/keypoints", "geopredict/keypoint_history"];

/// (class, frame bytes) of one malformed or unusual request, built from a good one.
fn malformed(good: Value) -> impl Strategy<Value = (&'static str, Vec<u8>)> {
    let bytes = wire::encode(&good);
    let n = bytes.len();
    let (g1, g2, g3, g4, b1, b2) = (good.clone(), good.clone(), good.clone(), good.clone(), bytes.clone(), bytes);
    prop_oneof![
        value().prop_map(|v| ("random msgpack value", wire::encode(&v))),
        (prop::sample::select(ARRAY_KEYS.to_vec()).prop_union(prop::sample::select(vec!["prompt", "noise_seed"])), value())
            .prop_map(move |(k, v)| ("a key holding any value", wire::encode(&with_key(&g1, k, v)))),
        (prop::sample::select(ARRAY_KEYS.to_vec()), array()).prop_map(move |(k, a)| ("an array of any dtype, shape and size", wire::encode(&with_key(&g2, k, a)))),
        (prop::sample::select(vec!["observation/state", "geopredict/keypoints", "geopredict/keypoint_history"]), 0usize..24, prop::sample::select(vec![f32::NAN, f32::INFINITY, f32::NEG_INFINITY]))
            .prop_map(move |(k, at, bad)| {
                let mut obs = observation(0);
                match k {
                    "observation/state" => obs.state[at % 8] = bad,
                    "geopredict/keypoints" => obs.keypoints[at % 8][at % 3] = bad,
                    _ => obs.keypoint_history[at % 4][at % 8][at % 3] = bad,
                }
                ("a non-finite state or keypoint", wire::encode(&request(&obs)))
            }),
        (0..n).prop_map(move |cut| ("a truncated request", b1[..cut].to_vec())),
        // In the headers and the small keys after the images (flips inside pixel data are
        // still good requests, and each good one costs an inference).
        prop::collection::vec((prop_oneof![0..64usize, n - 2048..n], any::<u8>()), 1..8).prop_map(move |flips| {
            let mut b = b2.clone();
            for (at, v) in flips {
                b[at] = v;
            }
            ("bytes flipped", b)
        }),
        (prop::sample::select(vec![0xdcu8, 0xdd, 0xde, 0xdf, 0xc5, 0xc6, 0xda, 0xdb]), prop::collection::vec(any::<u8>(), 0..32)).prop_map(|(marker, rest)| {
            let mut b = vec![marker, 0xff, 0xff, 0xff, 0xff];
            b.extend(rest);
            ("a huge claimed length", b)
        }),
        (1usize..200_000).prop_map(|depth| {
            let mut b = vec![0x91u8; depth];
            b.push(0xc0);
            ("deeply nested arrays", b)
        }),
        ".{0,6000}".prop_map(move |p| ("any prompt", wire::encode(&with_key(&g3, "prompt", Value::from(p))))),
        (1usize..2000, 1usize..2000).prop_map(move |(h, w)| {
            let (h, w) = (h.min(1_500_000 / w.max(1)).max(1), w);
            let img = wire::ndarray(&wire::NdArray::from_u8(vec![h, w, 3], vec![7; h * w * 3]));
            ("an image of any size", wire::encode(&with_key(&g4, "observation/image", img)))
        }),
    ]
}

#[test]
fn ten_thousand_malformed_requests_neither_crash_nor_stall_the_server() {
    let mut server = Server::start(&[]);
    let good = observation(0);
    let want = in_process(std::slice::from_ref(&good)).remove(0);
    let strategy = malformed(request(&good));
    let mut runner = TestRunner::deterministic();
    // class -> (cases, answered with a chunk, refused with 1011, refused with 1009)
    let mut classes: BTreeMap<&str, [usize; 4]> = BTreeMap::new();
    let mut examples: BTreeMap<&str, String> = BTreeMap::new();
    let cases = 10_000;
    let start = Instant::now();
    let mut rss_start = 0;
    for i in 0..cases {
        let (class, body) = strategy.new_tree(&mut runner).unwrap().current();
        let mut ws = server.connect();
        let row = classes.entry(class).or_default();
        row[0] += 1;
        match send(&mut ws, body) {
            Reply::Chunk(chunk) => {
                assert!(chunk.len() == 50 && chunk.iter().all(|a| a.len() == 7 && a.iter().all(|v| v.is_finite())), "{class}: a malformed chunk");
                row[1] += 1;
            }
            Reply::Refused { text, code } => {
                assert!(text.starts_with("bad request: ") || text.starts_with("policy error: ") || text == "expected a binary msgpack frame, got text", "{class}: {text}");
                match code {
                    Some(1011) => row[2] += 1,
                    Some(1009) => row[3] += 1,
                    other => panic!("{class}: close code {other:?} after {text:?}"),
                }
                examples.entry(class).or_insert_with(|| text.chars().take(140).collect());
            }
        }
        if i % 1000 == 999 || i == 199 {
            assert!(server.alive(), "the server died after {} cases", i + 1);
            match send(&mut server.connect(), wire::encode(&request(&good))) {
                Reply::Chunk(chunk) => assert_eq!(chunk, want, "after {} malformed requests a good one gets the in-process chunk", i + 1),
                other => panic!("a good request after {} malformed ones: {other:?}", i + 1),
            }
            if i == 199 {
                rss_start = server.rss_kib();
            }
        }
    }
    let rss_end = server.rss_kib();
    println!("{cases} generated requests in {:.1} s, each on its own connection; server RSS {rss_start} KiB after 200, {rss_end} KiB at the end", start.elapsed().as_secs_f64());
    println!("| class | cases | answered | refused, 1011 | refused, 1009 | an error it got |\n|---|---:|---:|---:|---:|---|");
    for (class, [n, ok, e1011, e1009]) in &classes {
        println!("| {class} | {n} | {ok} | {e1011} | {e1009} | {} |", examples.get(class).map_or("", String::as_str).replace('|', "/"));
    }
    assert_eq!(classes.values().map(|r| r[0]).sum::<usize>(), cases);
    assert!(classes.len() >= 9, "every class was generated: {classes:?}");
    assert!(classes["a huge claimed length"][2] + classes["a huge claimed length"][3] == classes["a huge claimed length"][0]);
    assert_eq!(classes["a non-finite state or keypoint"][1], 0, "a non-finite input was answered");
    assert!(rss_end < rss_start + 64 * 1024, "the server's memory grew from {rss_start} to {rss_end} KiB");
}

#[test]
fn sixteen_clients_get_the_in_process_chunks_with_flat_memory() {
    let (clients, per_client) = (16usize, 200usize);
    let server = Server::start(&["--max-batch", "8"]);
    // 32 distinct observations; with the deterministic sampler each has one right chunk.
    let observations: Vec<PolicyObservation> = (0..32).map(observation).collect();
    let want = in_process(&observations);
    let bodies: Vec<Vec<u8>> = observations.iter().map(|o| wire::encode(&request(o))).collect();
    // Warm-up: one round per client, then the memory the run starts from.
    let round = |requests: usize| -> Vec<Vec<(Duration, usize, Vec<Vec<f32>>)>> {
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..clients)
                .map(|c| {
                    let (bodies, server) = (&bodies, &server);
                    s.spawn(move || {
                        let mut ws = server.connect();
                        (0..requests)
                            .map(|r| {
                                let which = (c * 7 + r) % bodies.len();
                                let t = Instant::now();
                                match send(&mut ws, bodies[which].clone()) {
                                    Reply::Chunk(chunk) => (t.elapsed(), which, chunk),
                                    other => panic!("client {c} request {r}: {other:?}"),
                                }
                            })
                            .collect::<Vec<_>>()
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        })
    };
    round(2);
    let rss_start = server.rss_kib();
    let start = Instant::now();
    let results = round(per_client);
    let wall = start.elapsed().as_secs_f64();
    let rss_end = server.rss_kib();
    let mut latencies: Vec<f64> = Vec::new();
    for (c, answers) in results.iter().enumerate() {
        assert_eq!(answers.len(), per_client);
        for (r, (t, which, chunk)) in answers.iter().enumerate() {
            assert_eq!(chunk, &want[*which], "client {c} request {r} (observation {which}) differs from the in-process chunk");
            latencies.push(t.as_secs_f64() * 1e3);
        }
    }
    latencies.sort_by(f64::total_cmp);
    let pct = |p: f64| latencies[((latencies.len() - 1) as f64 * p).round() as usize];
    println!("| clients | requests | requests/s | p50 ms | p99 ms | server RSS start KiB | end KiB |\n|---:|---:|---:|---:|---:|---:|---:|");
    println!("| {clients} | {} | {:.1} | {:.1} | {:.1} | {rss_start} | {rss_end} |", latencies.len(), latencies.len() as f64 / wall, pct(0.5), pct(0.99));
    assert!(rss_end < rss_start + 64 * 1024, "the server's memory grew from {rss_start} to {rss_end} KiB over {} requests", latencies.len());
}

#[test]
fn connections_past_the_cap_are_refused_and_idle_ones_closed() {
    let server = Server::start(&["--max-connections", "2", "--idle-timeout", "2"]);
    let (a, b) = (server.connect(), server.connect());
    let stream = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    match tungstenite::client::client(format!("ws://127.0.0.1:{}", server.port), stream) {
        Err(tungstenite::HandshakeError::Failure(tungstenite::Error::Http(r))) => {
            assert_eq!(r.status().as_u16(), 503);
            let body = String::from_utf8_lossy(r.body().as_deref().unwrap_or_default()).to_string();
            assert!(body.contains("--max-connections 2"), "{body}");
        }
        Ok(_) => panic!("a third connection was accepted past --max-connections 2"),
        Err(e) => panic!("expected HTTP 503, got {e}"),
    }
    // Idle for the timeout: the server closes with 1001 and the slot frees.
    let mut a = a;
    let start = Instant::now();
    match a.read() {
        Ok(Message::Close(Some(f))) => {
            assert_eq!(u16::from(f.code), 1001);
            assert!(f.reason.contains("idle"), "{}", f.reason);
        }
        other => panic!("expected the idle close, got {other:?}"),
    }
    assert!(start.elapsed() < Duration::from_secs(10));
    drop((a, b));
    std::thread::sleep(Duration::from_millis(300));
    let mut c = server.connect();
    assert!(matches!(send(&mut c, wire::encode(&request(&observation(1)))), Reply::Chunk(_)), "a slot freed by the idle close serves again");
}

#[test]
fn serving_beyond_loopback_without_a_key_warns_once() {
    let first_lines = |host: &str, env_key: Option<&str>| -> String {
        let mut cmd = Command::new(bin());
        cmd.args(["serve", "--policy", "zero", "--host", host, "--port", "0"]).stdout(Stdio::piped()).stderr(Stdio::piped());
        match env_key {
            Some(k) => cmd.env("GEOPREDICT_API_KEY", k),
            None => cmd.env_remove("GEOPREDICT_API_KEY"),
        };
        let mut child = cmd.spawn().unwrap();
        BufReader::new(child.stdout.take().unwrap()).lines().next().unwrap().unwrap();
        child.kill().unwrap();
        let out = child.wait_with_output().unwrap();
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let open = first_lines("0.0.0.0", None);
    assert_eq!(open.lines().filter(|l| l.starts_with("warning: serving on 0.0.0.0:") && l.contains("without --api-key")).count(), 1, "{open}");
    assert_eq!(open.lines().count(), 1, "{open}");
    assert_eq!(first_lines("0.0.0.0", Some("k")), "", "a key set: no warning");
    assert_eq!(first_lines("127.0.0.1", None), "", "loopback: no warning");
}
