//! openpi's websocket protocol both ways, against openpi's own Python code (PyPI
//! `openpi-client` 0.1.2 and `websockets`): openpi's client against `geopredict-eval serve`,
//! `--policy ws://..` against a server built on openpi's wire code, and a closed-loop run
//! through `serve` that must equal the same run in-process.

mod common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use common::{bin, eval, eval_ok, openpi_client_python, records, without_timing};
use geopredict_envs::pyenv::project_root;
use serde_json::Value;

const CHECKPOINT: &str = "checkpoints/geopredict-small-libero-object";
const INSTRUCTION: &str = "pick up the alphabet soup and place it in the basket";

/// A server process, killed when dropped; `port` read from the first line it prints.
struct Server {
    child: Child,
    port: u16,
}

impl Server {
    /// Starts `cmd` and reads the port from the first stdout line that has `marker` before it.
    fn start(mut cmd: Command, marker: &str) -> Server {
        let mut child = cmd.stdout(Stdio::piped()).spawn().expect("starting the server");
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let line = loop {
            let line = lines.next().unwrap_or_else(|| panic!("the server exited before printing {marker:?}")).unwrap();
            if line.contains(marker) {
                break line;
            }
        };
        let rest = &line[line.find(marker).unwrap() + marker.len()..];
        let port = rest.chars().take_while(char::is_ascii_digit).collect::<String>().parse().unwrap_or_else(|_| panic!("no port in {line:?}"));
        Server { child, port }
    }

    /// `geopredict-eval serve ARGS` on a free port.
    fn ours(args: &[&str]) -> Server {
        let mut cmd = Command::new(bin());
        cmd.args(["serve", "--host", "127.0.0.1", "--port", "0"]).args(args);
        Server::start(cmd, "on ws://127.0.0.1:")
    }

    /// The shipped GeoPredict checkpoint behind `serve`.
    fn geopredict() -> Server {
        Server::ours(&["--checkpoint", project_root().join(CHECKPOINT).to_str().unwrap()])
    }

    /// envs/python/tools/openpi_test_server.py, logging requests to `log`.
    fn python(log: &Path, extra: &[&str]) -> Server {
        let mut cmd = Command::new(openpi_client_python());
        cmd.arg(tool("openpi_test_server.py")).arg("--log").arg(log).args(extra);
        Server::start(cmd, "listening on ")
    }

    fn url(&self) -> String {
        format!("ws://127.0.0.1:{}", self.port)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn tool(name: &str) -> PathBuf {
    project_root().join("envs/python/tools").join(name)
}

/// A short closed-loop run of libero-object task 0, init state 0.
fn run_args<'a>(out: &'a str, policy: &'a str, max_steps: &'a str) -> Vec<&'a str> {
    vec!["--suite", "libero-object", "--tasks", "0", "--trials", "1", "--workers", "1", "--max-steps", max_steps, "--rerun", "off", "--policy", policy, "--out", out]
}

/// envs/python/tools/openpi_client_probe.py against `server`: its JSON report.
fn probe(server: &Server, extra: &[&str]) -> Value {
    let out = Command::new(openpi_client_python()).arg(tool("openpi_client_probe.py")).args(["127.0.0.1", &server.port.to_string()]).args(extra).output().unwrap();
    assert!(out.status.success(), "probe failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn openpis_client_gets_chunks_from_our_server_and_bad_frames_get_openpis_error_path() {
    // pi0 (the golden test weights, a tiny tokenizer) reads exactly openpi's LIBERO request.
    let tmp = tempfile::tempdir().unwrap();
    let tok = tmp.path().join("tokenizer.model");
    std::fs::write(&tok, geopredict_policy::io::tokenizer::fixture::tiny_model_bytes()).unwrap();
    let golden = project_root().join("../shared/golden/pi0_tiny");
    let server = Server::ours(&["--policy", "pi0", "--checkpoint", golden.to_str().unwrap(), "--tokenizer", tok.to_str().unwrap(), "--no-normalize"]);
    let report = probe(&server, &[]);

    assert_eq!(report["actions_shape"], serde_json::json!([50, 7]), "{report}");
    assert_eq!(report["actions_dtype"], "float32");
    assert_eq!(report["actions_finite"], true);
    assert_eq!(report["metadata"]["policy"], "pi0");
    assert_eq!(report["metadata"]["checkpoint_hash"].as_str().map(str::len), Some(12), "{report}");
    assert_eq!(report["metadata"]["noise_scale"], 1.0, "pi0's sampler unless --noise-scale says otherwise: {report}");
    assert_eq!(report["server_timing"], serde_json::json!(["infer_ms"]), "a connection's first response has no previous round");
    assert_eq!(report["second_server_timing"], serde_json::json!(["infer_ms", "prev_total_ms"]));
    // openpi's client sends no seed: the server seeds by request order on the connection.
    assert_eq!(report["second_request_differs"], true);
    assert_eq!(report["new_connection_repeats_first"], true, "the bad frames left the server serving: {report}");

    let error = |name: &str| (report["errors"][name][0].as_str().unwrap().to_string(), report["errors"][name][1].as_u64());
    for (name, says, close) in [
        ("float_image", "uint8", 1011),
        ("no_state", "no observation/state", 1011),
        ("truncated", "msgpack", 1011),
        ("text_frame", "binary msgpack", 1011),
        ("nan_state", "observation/state: entry 2 is NaN", 1011),
        ("empty_image", "a 0x224 image", 1011),
        ("long_prompt", "more than the 4096 a prompt may have", 1011),
        // 27 MB: past the 16 MiB message limit, refused before its payload is read.
        ("huge_image", "more than this server's 16777216", 1009),
    ] {
        let (text, code) = error(name);
        assert!(text.contains(says), "{name}: the error text {text:?} should say {says:?}");
        assert_eq!(code, Some(close), "{name}: close code after the error text");
    }
    assert_eq!(report["healthz"], serde_json::json!([200, "OK\n"]));
    drop(server);

    // GeoPredict also reads the arm's keypoints, which openpi's client does not send: refused
    // with what to send.
    let reply = probe(&Server::geopredict(), &["--once"]);
    let error = reply["error"].as_str().unwrap_or_else(|| panic!("GeoPredict answered a request without keypoints: {reply}"));
    assert!(error.contains("geopredict/keypoints") && error.contains("serve a pi0 checkpoint"), "{error}");

    // `--api-key` (here from GEOPREDICT_API_KEY): openpi's client with the key is served, a
    // handshake without it or with another gets HTTP 401.
    let mut cmd = Command::new(bin());
    cmd.args(["serve", "--host", "127.0.0.1", "--port", "0", "--policy", "pi0", "--checkpoint", golden.to_str().unwrap(), "--tokenizer", tok.to_str().unwrap(), "--no-normalize"]);
    cmd.env("GEOPREDICT_API_KEY", "s3cret");
    let keyed = Server::start(cmd, "on ws://127.0.0.1:");
    let report = probe(&keyed, &["--api-key", "s3cret"]);
    assert_eq!(report, serde_json::json!({"without_key": 401, "wrong_key": 401, "right_key": 101, "with_key_shape": [50, 7]}));
}

#[test]
fn our_client_sends_openpis_libero_request_and_a_failing_server_makes_infra_records() {
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("requests.jsonl");
    let dump = tmp.path().join("dump");
    std::fs::create_dir(&dump).unwrap();
    let server = Server::python(&log, &["--api-key", "s3cret", "--dump", dump.to_str().unwrap()]);
    let out = tmp.path().join("run");
    let mut args = run_args(out.to_str().unwrap(), "", "10");
    let url = server.url();
    *args.iter_mut().find(|a| a.is_empty()).unwrap() = &url;
    let mut with_key = args.clone();
    with_key.extend(["--api-key", "s3cret"]);
    eval_ok(&with_key);
    let recs = records(&out);
    assert_eq!(recs.len(), 1);
    assert_eq!((&recs[0]["failure_kind"], &recs[0]["error"]), (&Value::from("policy"), &Value::Null), "a policy failure (not done in 10 steps), not infra: {}", recs[0]);
    assert_eq!(recs[0]["steps"], 10);
    assert_eq!(recs[0]["policy"], url.as_str());

    let requests: Vec<Value> = std::fs::read_to_string(&log).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    // 10 policy steps, replanning every 5 (openpi's LIBERO client): two requests.
    assert_eq!(requests.len(), 2, "{requests:?}");
    for r in &requests {
        for key in ["observation/image", "observation/wrist_image"] {
            assert_eq!(r[key], serde_json::json!({"shape": [224, 224, 3], "dtype": "uint8"}), "{key}: {r}");
        }
        assert_eq!(r["observation/state"], serde_json::json!({"shape": [8], "dtype": "float32"}));
        assert_eq!(r["prompt"]["value"], INSTRUCTION);
        assert_eq!(r["noise_seed"]["scalar"], "uint64");
    }
    assert_ne!(requests[0]["noise_seed"], requests[1]["noise_seed"], "each request carries its own seed");

    // The first request's images are what openpi's client makes of the same frames with
    // openpi-client's own image tools (libero_object has no fixtures: openpi's episode 0 scene).
    let frames = tempfile::tempdir().unwrap();
    let frames_dir = frames.path().to_str().unwrap();
    common::python_tool("openpi_sequence.py", &["--benchmark", "libero_object", "--task", "0", "--episodes", "1", "--out", frames_dir]);
    for (cam, key) in [("agentview", "observation_image"), ("robot0_eye_in_hand", "observation_wrist_image")] {
        let want = frames.path().join(format!("{cam}_openpi.rgb"));
        let status = Command::new(openpi_client_python())
            .arg(tool("openpi_client_images.py"))
            .arg(frames.path().join(format!("{cam}_0.rgb")))
            .args(["256", "256"])
            .arg(&want)
            .status()
            .unwrap();
        assert!(status.success());
        let (sent, want) = (std::fs::read(dump.join(format!("{key}.rgb"))).unwrap(), std::fs::read(&want).unwrap());
        assert_eq!(sent.len(), 224 * 224 * 3);
        let differing = sent.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(differing, 0, "{cam}: {differing} bytes differ from openpi-client's image_tools");
    }

    // A wrong key fails at once with one line, before any episode runs.
    let refused_dir = tmp.path().join("refused");
    let refused = eval(&[&run_args(refused_dir.to_str().unwrap(), &url, "10")[..], &["--api-key", "wrong"]].concat());
    assert!(!refused.status.success());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(stderr.contains("HTTP 401") && stderr.contains("check --api-key"), "{stderr}");
    assert!(!refused_dir.exists(), "nothing written for a refused connection");
    drop(server);

    // A server that fails mid-episode: the episode is an infra failure carrying the server's
    // message (retried, as a worker fault is), and the run exits non-zero.
    let failing = Server::python(&log, &["--fail-after", "1"]);
    let out = tmp.path().join("failing");
    let url = failing.url();
    let args = run_args(out.to_str().unwrap(), &url, "10");
    let run = eval(&args);
    assert!(!run.status.success(), "an all-infra run exits non-zero");
    let recs = records(&out);
    assert_eq!(recs.len(), 1);
    assert_eq!(recs[0]["failure_kind"], "infra", "{}", recs[0]);
    let error = recs[0]["error"].as_str().unwrap();
    assert!(error.contains("test server told to fail"), "the server's message is kept: {error}");
    drop(failing);

    // A server whose chunk holds a NaN: never executed; the episode is an infra failure that
    // names the server and the bad entry.
    let nan = Server::python(&log, &["--nan-after", "1"]);
    let out = tmp.path().join("nan");
    let url = nan.url();
    let run = eval(&run_args(out.to_str().unwrap(), &url, "10"));
    assert!(!run.status.success());
    let recs = records(&out);
    assert_eq!(recs[0]["failure_kind"], "infra", "{}", recs[0]);
    let error = recs[0]["error"].as_str().unwrap();
    assert!(error.contains(&url) && error.contains("not finite") && error.contains("step 3, dimension 2"), "{error}");
}

#[test]
fn a_run_through_serve_equals_the_same_run_in_process() {
    let tmp = tempfile::tempdir().unwrap();
    let checkpoint = project_root().join(CHECKPOINT);
    let local = tmp.path().join("local");
    let mut args = run_args(local.to_str().unwrap(), "geopredict", "15");
    let ckpt = checkpoint.to_str().unwrap();
    args.extend(["--checkpoint", ckpt]);
    eval_ok(&args);

    let server = Server::geopredict();
    let remote = tmp.path().join("remote");
    let url = server.url();
    eval_ok(&run_args(remote.to_str().unwrap(), &url, "15"));

    let strip = |r: &Value| {
        let mut r = without_timing(r);
        r.as_object_mut().unwrap().remove("policy");
        r
    };
    let (a, b) = (records(&local), records(&remote));
    assert_eq!(a.len(), 1);
    assert_eq!(a.iter().map(strip).collect::<Vec<_>>(), b.iter().map(strip).collect::<Vec<_>>(), "same chunks, same trajectory");
    assert_ne!(a[0]["final_eef_pos"], serde_json::json!([0.0, 0.0, 0.0]));

    // The remote folder is stamped with the checkpoint hash the server announces: the same
    // content hash the in-process run records, so the two folders name the same weights.
    let info = |dir: &Path| -> Value { serde_json::from_str(&std::fs::read_to_string(dir.join("run.json")).unwrap()).unwrap() };
    let (li, ri) = (info(&local), info(&remote));
    assert!(li["checkpoint_hash"].as_str().is_some_and(|h| h.len() == 12), "{li}");
    assert_eq!(ri["checkpoint_hash"], li["checkpoint_hash"], "{ri}");
}

#[test]
fn our_client_waits_for_a_late_server_and_resends_after_a_dropped_connection() {
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("requests.jsonl");
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let url = format!("ws://127.0.0.1:{port}");
    let out = tmp.path().join("run");
    let run = Command::new(bin()).args(run_args(out.to_str().unwrap(), &url, "10")).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    // Nothing listens for 3 s: the client backs off and retries.
    std::thread::sleep(std::time::Duration::from_secs(3));
    let _server = Server::python(&log, &["--port", &port.to_string(), "--drop-at", "2"]);
    let done = run.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&done.stderr);
    assert!(done.status.success(), "{stderr}");
    assert!(stderr.contains(&format!("waiting for the policy server at {url}")), "{stderr}");

    let recs = records(&out);
    assert_eq!(recs.len(), 1);
    assert_eq!((&recs[0]["failure_kind"], &recs[0]["infra_retries"], &recs[0]["steps"]), (&Value::from("policy"), &Value::from(0), &Value::from(10)), "{}", recs[0]);
    // Request 2 was dropped unanswered and resent on a new connection: same seed, same request.
    let requests: Vec<Value> = std::fs::read_to_string(&log).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(requests.len(), 3, "{requests:?}");
    assert_eq!(requests[1], requests[2]);
    assert_ne!(requests[0]["noise_seed"], requests[1]["noise_seed"]);
}
