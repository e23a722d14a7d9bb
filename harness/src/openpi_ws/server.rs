//! `geopredict-eval serve`: our policies behind openpi's websocket protocol. One thread per
//! connection decodes requests; one policy thread batches the requests that arrive together
//! into one `infer` call: after the first it waits at most `batch_wait` for the other open
//! connections' requests (up to `max_batch`), and not at all when only one client is connected.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use geopredict_policy::{Policy, PolicyObservation, PolicyOutput};
use rmpv::Value;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::CloseFrame;
use tungstenite::Message;

use super::{parse_request, response, wire, ServerTiming, HISTORY_KEY, KEYPOINTS_KEY};

#[derive(Debug, Clone)]
pub struct ServeSettings {
    /// Requests batched into one policy call at most.
    pub max_batch: usize,
    /// How long the policy thread waits for more requests after the first of a batch.
    pub batch_wait: Duration,
    /// Sent to every client on connect.
    pub metadata: Value,
    /// The policy reads GeoPredict's keypoint inputs: a request without them is refused with
    /// what to send, before it reaches the policy.
    pub needs_keypoints: bool,
}

/// One request waiting for the policy thread.
struct Job {
    obs: PolicyObservation,
    reply: mpsc::Sender<std::result::Result<(PolicyOutput, f64), String>>,
}

/// Serves `policy` on `listener` until the process ends.
pub fn serve(policy: Box<dyn Policy>, listener: TcpListener, settings: ServeSettings) -> Result<()> {
    let (jobs, queue) = mpsc::channel::<Job>();
    let clients = Arc::new(AtomicUsize::new(0));
    let (s, c) = (settings.clone(), clients.clone());
    std::thread::Builder::new().name("policy".into()).spawn(move || policy_loop(policy, queue, &s, &c))?;
    for stream in listener.incoming() {
        let Ok(stream) = stream else { continue };
        let jobs = jobs.clone();
        let settings = settings.clone();
        let clients = clients.clone();
        std::thread::spawn(move || {
            let peer = stream.peer_addr().map(|a| a.to_string()).unwrap_or_default();
            if let Err(e) = connection(stream, jobs, &settings, &clients) {
                eprintln!("serve: client {peer}: {e:#}");
            }
        });
    }
    Ok(())
}

fn policy_loop(mut policy: Box<dyn Policy>, queue: mpsc::Receiver<Job>, settings: &ServeSettings, clients: &AtomicUsize) {
    while let Ok(first) = queue.recv() {
        let mut batch = vec![first];
        let deadline = Instant::now() + settings.batch_wait;
        while batch.len() < settings.max_batch.min(clients.load(Ordering::SeqCst)) {
            let left = deadline.saturating_duration_since(Instant::now());
            match queue.recv_timeout(left) {
                Ok(job) => batch.push(job),
                Err(_) => break,
            }
        }
        let observations: Vec<PolicyObservation> = batch.iter().map(|j| j.obs.clone()).collect();
        let start = Instant::now();
        let result = policy.infer(&observations);
        let infer_ms = start.elapsed().as_secs_f64() * 1e3;
        match result {
            Ok(outputs) => {
                for (job, out) in batch.into_iter().zip(outputs) {
                    let _ = job.reply.send(Ok((out, infer_ms)));
                }
            }
            Err(e) => {
                let msg = format!("{e:#}");
                for job in batch {
                    let _ = job.reply.send(Err(msg.clone()));
                }
            }
        }
    }
}

/// Answers `GET /healthz` (a plain HTTP request, no websocket upgrade) with 200 OK, as
/// openpi's server does; returns false for anything else, leaving the bytes unread.
fn health_check(stream: &mut TcpStream) -> Result<bool> {
    let mut head = [0u8; 2048];
    stream.set_read_timeout(Some(Duration::from_secs(10)))?;
    let start = Instant::now();
    let n = loop {
        let n = stream.peek(&mut head)?;
        if n == 0 || head[..n].windows(4).any(|w| w == b"\r\n\r\n") || n == head.len() || start.elapsed() > Duration::from_secs(10) {
            break n;
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    let text = String::from_utf8_lossy(&head[..n]).to_ascii_lowercase();
    if !text.starts_with("get /healthz") || text.contains("upgrade: websocket") {
        return Ok(false);
    }
    let mut sink = vec![0u8; n];
    stream.read_exact(&mut sink)?;
    stream.write_all(b"HTTP/1.1 200 OK\r\nContent-Type: text/plain\r\nContent-Length: 3\r\nConnection: close\r\n\r\nOK\n")?;
    Ok(true)
}

/// Counts a websocket client while it is connected.
struct Connected<'a>(&'a AtomicUsize);

impl<'a> Connected<'a> {
    fn new(n: &'a AtomicUsize) -> Self {
        n.fetch_add(1, Ordering::SeqCst);
        Self(n)
    }
}

impl Drop for Connected<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

fn connection(mut stream: TcpStream, jobs: mpsc::Sender<Job>, settings: &ServeSettings, clients: &AtomicUsize) -> Result<()> {
    if health_check(&mut stream)? {
        return Ok(());
    }
    stream.set_read_timeout(None)?;
    stream.set_nodelay(true)?;
    let mut ws = tungstenite::accept(stream).map_err(|e| anyhow::anyhow!("websocket handshake failed: {e}"))?;
    let _counted = Connected::new(clients);
    ws.send(Message::Binary(wire::encode(&settings.metadata).into()))?;
    let mut prev_total_ms = None;
    let mut requests = 0u64;
    loop {
        let start = Instant::now();
        let body = match ws.read() {
            Ok(Message::Binary(b)) => b,
            // openpi's client ends by dropping the TCP connection, without a close frame.
            Ok(Message::Close(_))
            | Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::Protocol(tungstenite::error::ProtocolError::ResetWithoutClosingHandshake)) => return Ok(()),
            Ok(Message::Text(_)) => return fail(&mut ws, "expected a binary msgpack frame, got text"),
            Ok(_) => continue,
            Err(e) => return Err(e.into()),
        };
        // Requests without a seed (openpi's client) get one from their order on the connection.
        let obs = match wire::decode(&body).and_then(|v| parse_request(&v, requests)) {
            Ok(obs) => obs,
            Err(e) => return fail(&mut ws, &format!("bad request: {e:#}")),
        };
        if settings.needs_keypoints && obs.keypoints.is_empty() {
            return fail(
                &mut ws,
                &format!(
                    "bad request: this server's GeoPredict policy reads the arm's keypoints: send {KEYPOINTS_KEY} ([K, 3] world metres: the 7 arm-joint anchors and the end effector) and {HISTORY_KEY} ([T, K, 3], earlier calls), as geopredict-eval's client does; openpi's LIBERO client does not, so serve a pi0 checkpoint to it"
                ),
            );
        }
        requests += 1;
        let (tx, rx) = mpsc::channel();
        jobs.send(Job { obs, reply: tx }).context("the policy thread stopped")?;
        let (out, infer_ms) = match rx.recv().context("the policy thread stopped")? {
            Ok(r) => r,
            Err(msg) => return fail(&mut ws, &format!("policy error: {msg}")),
        };
        ws.send(Message::Binary(wire::encode(&response(&out, ServerTiming { infer_ms, prev_total_ms })).into()))?;
        prev_total_ms = Some(start.elapsed().as_secs_f64() * 1e3);
    }
}

/// openpi's error path: the message as a text frame, then close code 1011.
fn fail(ws: &mut tungstenite::WebSocket<TcpStream>, msg: &str) -> Result<()> {
    ws.send(Message::Text(msg.to_string().into()))?;
    ws.close(Some(CloseFrame { code: CloseCode::Error, reason: "Internal server error. Message included in previous frame.".into() }))?;
    // Let the close handshake finish so the client reads the text frame before the close.
    while ws.read().is_ok() {}
    anyhow::bail!("{msg}")
}

/// `geopredict-eval serve`: loads the policy, binds, prints `serving POLICY on ws://HOST:PORT`
/// (the real port when `--port 0`) and serves until killed.
pub fn run(args: &crate::cli::ServeArgs) -> Result<()> {
    anyhow::ensure!(args.max_batch >= 1, "--max-batch must be at least 1");
    crate::cli::check_noise_scale(args.noise_scale)?;
    let policy = crate::run::load_policy(&args.policy, args.checkpoint.as_deref(), args.tokenizer.as_deref(), args.no_normalize, false, args.noise_scale)?;
    let hash = crate::run::checkpoint_hash(args.checkpoint.as_deref(), args.tokenizer.as_deref())?;
    let listener = TcpListener::bind((args.host.as_str(), args.port)).with_context(|| format!("cannot listen on {}:{}; choose another --port", args.host, args.port))?;
    let addr = listener.local_addr()?;
    let text = |s: Option<String>| s.map_or(Value::Nil, Value::from);
    let metadata = Value::Map(vec![
        (Value::from("server"), Value::from(concat!("geopredict-eval ", env!("CARGO_PKG_VERSION")))),
        (Value::from("policy"), Value::from(args.policy.as_str())),
        (Value::from("checkpoint"), text(args.checkpoint.as_ref().map(|p| p.display().to_string()))),
        (Value::from("checkpoint_hash"), text(hash)),
        (Value::from("noise_scale"), Value::F64(args.noise_scale as f64)),
    ]);
    println!("serving {} on ws://{addr} (GET /healthz answers OK)", args.policy);
    std::io::stdout().flush()?;
    let needs_keypoints = args.policy == "geopredict";
    serve(policy, listener, ServeSettings { max_batch: args.max_batch, batch_wait: Duration::from_millis(args.batch_wait_ms), metadata, needs_keypoints })
}
