//! `geopredict-eval serve`: our policies behind openpi's websocket protocol. One thread per
//! connection decodes and checks requests and writes responses; one policy thread batches the
//! requests that arrive together into one `infer` call: after the first it waits at most
//! `batch_wait` for the other open connections' requests (up to `max_batch`), and not at all
//! when only one client is connected.
//!
//! What one client can cost the others is bounded (README, "openpi's websocket protocol"): a frame is at most
//! `max_message_bytes` (larger ones get close code 1009 before their payload is read), a
//! request's images, state, keypoints and prompt are checked for size and finiteness before it
//! reaches the policy, at most `max_connections` are open (more get HTTP 503), an idle one is
//! closed, and the policy thread never writes to a socket, so a client that stops reading
//! stalls only its own connection until the write timeout drops it. A chunk that comes out
//! non-finite is an error to its client, never sent as actions.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Args;
use geopredict_policy::{Policy, PolicyObservation, PolicyOutput};
use rmpv::Value;
use tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tungstenite::Message;

use super::{check_finite_chunk, parse_request, response, wire, ServerTiming, HISTORY_KEY, KEYPOINTS_KEY};

#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    /// `pi0`, `geopredict` (both need --checkpoint) or `zero`.
    #[arg(long, default_value = "geopredict")]
    pub policy: String,
    /// Checkpoint folder (config.json, safetensors, norm_stats.json, tokenizer), as `--policy
    /// pi0|geopredict --checkpoint` of a run takes it.
    #[arg(long)]
    pub checkpoint: Option<std::path::PathBuf>,
    /// SentencePiece tokenizer when the checkpoint folder has none.
    #[arg(long)]
    pub tokenizer: Option<std::path::PathBuf>,
    /// Serve a checkpoint without norm_stats.json (test weights).
    #[arg(long)]
    pub no_normalize: bool,
    /// Address to listen on. The default, 0.0.0.0, is every interface: anyone who can reach
    /// this machine can query the policy, so set --api-key (or bind 127.0.0.1 and tunnel).
    #[arg(long, default_value = "0.0.0.0")]
    pub host: String,
    /// Port (openpi's default is 8000; 0 picks a free one and prints it).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Answer only handshakes carrying openpi's `Authorization: Api-Key KEY` header (others get
    /// HTTP 401). Also read from GEOPREDICT_API_KEY.
    #[arg(long, env = "GEOPREDICT_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Open connections at most; more are answered HTTP 503 until one closes.
    #[arg(long, default_value_t = 64)]
    pub max_connections: usize,
    /// Seconds a connection may wait between requests before the server closes it (code 1001).
    #[arg(long, default_value_t = 300)]
    pub idle_timeout: u64,
    /// Largest websocket message accepted, in MiB; a larger one is refused with close code
    /// 1009 before its payload is read.
    #[arg(long, default_value_t = 16)]
    pub max_message_mb: usize,
    /// Requests from different clients batched into one policy call at most (1: no batching).
    #[arg(long, default_value_t = 8)]
    pub max_batch: usize,
    /// Milliseconds the policy waits for more requests after the first of a batch.
    #[arg(long, default_value_t = 5)]
    pub batch_wait_ms: u64,
    /// Standard deviation of the sampler's initial noise, as for a run (1 = pi0's N(0, 1);
    /// 0 deterministic); sent to clients in the metadata.
    #[arg(long, default_value_t = 1.0)]
    pub noise_scale: f32,
}

/// How long a response write may block before the client is dropped (it stopped reading).
const WRITE_TIMEOUT: Duration = Duration::from_secs(30);
/// How long a new connection may take to send its HTTP request.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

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
    /// openpi's `Api-Key` every handshake must carry, if any.
    pub api_key: Option<String>,
    /// Connections open at once at most (health checks and handshakes included).
    pub max_connections: usize,
    /// A connection with no request for this long is closed.
    pub idle_timeout: Duration,
    /// Largest websocket message (and frame) read.
    pub max_message_bytes: usize,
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
    let open = Arc::new(AtomicUsize::new(0));
    let (s, c) = (settings.clone(), clients.clone());
    std::thread::Builder::new().name("policy".into()).spawn(move || policy_loop(policy, queue, &s, &c))?;
    for stream in listener.incoming() {
        let Ok(stream) = stream else { continue };
        // Counted before the thread starts, so a burst cannot overshoot the cap.
        if open.fetch_add(1, Ordering::SeqCst) >= settings.max_connections {
            open.fetch_sub(1, Ordering::SeqCst);
            refuse_busy(stream, settings.max_connections);
            continue;
        }
        let (jobs, settings, clients, open) = (jobs.clone(), settings.clone(), clients.clone(), open.clone());
        std::thread::spawn(move || {
            let _open = Counted(&open);
            let peer = stream.peer_addr().map(|a| a.to_string()).unwrap_or_default();
            if let Err(e) = connection(stream, jobs, &settings, &clients) {
                eprintln!("serve: client {peer}: {e:#}");
            }
        });
    }
    Ok(())
}

/// HTTP 503 with the reason, written from the accept loop (no thread for a connection over
/// the cap). The request is read first (briefly), so closing does not reset the answer away.
fn refuse_busy(mut stream: TcpStream, max: usize) {
    let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
    let _ = stream.set_write_timeout(Some(Duration::from_secs(1)));
    let mut head = [0u8; 4096];
    let _ = stream.read(&mut head);
    let body = format!("the policy server has its --max-connections {max} clients connected; retry later\n");
    // One write: `write!` on a bare stream sends each formatted piece as its own segment, and a
    // client that parses the response as soon as its headers arrive (tungstenite does) then
    // sees an empty body.
    let response = format!("HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nRetry-After: 5\r\nConnection: close\r\n\r\n{body}", body.len());
    let _ = stream.write_all(response.as_bytes());
    let _ = stream.shutdown(std::net::Shutdown::Write);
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
        // A panic inside the model (a bug, or an input no check caught) fails this batch's
        // requests instead of ending the policy thread, and with it every connection.
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| policy.infer(&observations)))
            .unwrap_or_else(|panic| Err(anyhow::anyhow!("the policy panicked: {}", panic_text(&panic))));
        let infer_ms = start.elapsed().as_secs_f64() * 1e3;
        match result {
            Ok(outputs) => {
                for (job, out) in batch.into_iter().zip(outputs) {
                    let checked = check_finite_chunk(&out.actions).map(|()| (out, infer_ms)).map_err(|e| format!("{e:#}; no actions were sent for this request"));
                    let _ = job.reply.send(checked);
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

fn panic_text(panic: &Box<dyn std::any::Any + Send>) -> String {
    panic.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| panic.downcast_ref::<String>().cloned()).unwrap_or_else(|| "(no message)".into())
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

/// Counts a connection (or a websocket client) while it is open.
struct Counted<'a>(&'a AtomicUsize);

impl Drop for Counted<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Whether `header` is `Api-Key KEY`, compared in time independent of where they differ.
fn authorized(header: Option<&[u8]>, key: &str) -> bool {
    let want = format!("Api-Key {key}");
    let Some(got) = header else { return false };
    got.len() == want.len() && got.iter().zip(want.as_bytes()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
}

fn connection(mut stream: TcpStream, jobs: mpsc::Sender<Job>, settings: &ServeSettings, clients: &AtomicUsize) -> Result<()> {
    if health_check(&mut stream)? {
        return Ok(());
    }
    stream.set_read_timeout(Some(HANDSHAKE_TIMEOUT))?;
    stream.set_write_timeout(Some(WRITE_TIMEOUT))?;
    stream.set_nodelay(true)?;
    let check_key = |req: &Request, resp: Response| -> std::result::Result<Response, ErrorResponse> {
        match &settings.api_key {
            Some(key) if !authorized(req.headers().get("authorization").map(|v| v.as_bytes()), key) => {
                let mut refused = ErrorResponse::new(Some("this policy server needs openpi's `Authorization: Api-Key KEY` header (the client's --api-key)\n".into()));
                *refused.status_mut() = tungstenite::http::StatusCode::UNAUTHORIZED;
                Err(refused)
            }
            _ => Ok(resp),
        }
    };
    let config = WebSocketConfig::default().max_message_size(Some(settings.max_message_bytes)).max_frame_size(Some(settings.max_message_bytes));
    let mut ws = tungstenite::accept_hdr_with_config(stream, check_key, Some(config)).map_err(|e| anyhow::anyhow!("websocket handshake failed: {e}"))?;
    ws.get_ref().set_read_timeout(Some(settings.idle_timeout))?;
    clients.fetch_add(1, Ordering::SeqCst);
    let _counted = Counted(clients);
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
            Err(tungstenite::Error::Capacity(tungstenite::error::CapacityError::MessageTooLong { size, max_size })) => {
                return too_big(ws, size, max_size);
            }
            Err(tungstenite::Error::Io(e)) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                let secs = settings.idle_timeout.as_secs();
                let _ = ws.close(Some(CloseFrame { code: CloseCode::Away, reason: format!("idle for {secs} s (serve --idle-timeout)").into() }));
                let _ = ws.flush();
                return Ok(());
            }
            Err(e) => return Err(e.into()),
        };
        // Requests without a seed (openpi's client) get one from their order on the connection.
        let obs = match wire::decode(&body).and_then(|v| parse_request(&v, requests)) {
            Ok(obs) => obs,
            Err(e) => return fail(&mut ws, &format!("bad request: {e:#}")),
        };
        drop(body);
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
        // Written here, not on the policy thread: a client that stops reading blocks only its
        // own connection, until WRITE_TIMEOUT drops it.
        ws.send(Message::Binary(wire::encode(&response(&out, ServerTiming { infer_ms, prev_total_ms })).into()))?;
        prev_total_ms = Some(start.elapsed().as_secs_f64() * 1e3);
    }
}

/// A message over the size limit: its text and close code 1009 (message too big), sent before
/// its payload is read; the rest of the payload is read and dropped for a moment, so the
/// client's TCP stack does not reset the answer away.
fn too_big(mut ws: tungstenite::WebSocket<TcpStream>, size: usize, max: usize) -> Result<()> {
    let msg = format!("bad request: a {size}-byte message, more than this server's {max} (serve --max-message-mb); send 224 x 224 images, as openpi's LIBERO client does");
    let _ = ws.send(Message::Text(msg.clone().into()));
    let _ = ws.close(Some(CloseFrame { code: CloseCode::Size, reason: "Message too big. Message included in previous frame.".into() }));
    let _ = ws.flush();
    let stream = ws.get_mut();
    let _ = stream.set_read_timeout(Some(Duration::from_secs(2)));
    let (mut sink, mut drained, until) = (vec![0u8; 1 << 16], 0usize, Instant::now() + Duration::from_secs(5));
    while drained < size.saturating_add(1 << 16) && Instant::now() < until {
        match stream.read(&mut sink) {
            Ok(0) | Err(_) => break,
            Ok(n) => drained += n,
        }
    }
    anyhow::bail!("{msg}")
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
pub fn run(args: &ServeArgs) -> Result<()> {
    anyhow::ensure!(args.max_batch >= 1, "--max-batch must be at least 1");
    anyhow::ensure!(args.max_connections >= 1, "--max-connections must be at least 1");
    anyhow::ensure!(args.idle_timeout >= 1, "--idle-timeout must be at least 1 second");
    anyhow::ensure!((1..=1024).contains(&args.max_message_mb), "--max-message-mb must be 1..=1024");
    anyhow::ensure!(args.api_key.as_deref() != Some(""), "--api-key (or GEOPREDICT_API_KEY) is empty; give a key or leave it unset");
    crate::policies::check_noise_scale(args.noise_scale)?;
    let policy = crate::policies::load_policy(&args.policy, args.checkpoint.as_deref(), args.tokenizer.as_deref(), args.no_normalize, false, args.noise_scale)?;
    let hash = crate::policies::checkpoint_hash(args.checkpoint.as_deref(), args.tokenizer.as_deref())?;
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
    if args.api_key.is_none() && !addr.ip().is_loopback() {
        eprintln!("warning: serving on {addr} without --api-key: anyone who can reach this address can query the policy (bind --host 127.0.0.1, or set --api-key / GEOPREDICT_API_KEY)");
    }
    println!("serving {} on ws://{addr} (GET /healthz answers OK)", args.policy);
    std::io::stdout().flush()?;
    let needs_keypoints = args.policy == "geopredict";
    serve(
        policy,
        listener,
        ServeSettings {
            max_batch: args.max_batch,
            batch_wait: Duration::from_millis(args.batch_wait_ms),
            metadata,
            needs_keypoints,
            api_key: args.api_key.clone(),
            max_connections: args.max_connections,
            idle_timeout: Duration::from_secs(args.idle_timeout),
            max_message_bytes: args.max_message_mb << 20,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::authorized;

    #[test]
    fn only_openpis_exact_api_key_header_passes() {
        assert!(authorized(Some(b"Api-Key s3cret"), "s3cret"));
        for bad in [&b"Api-Key s3cre"[..], b"Api-Key s3cretx", b"api-key s3cret", b"Bearer s3cret", b""] {
            assert!(!authorized(Some(bad), "s3cret"), "{:?}", String::from_utf8_lossy(bad));
        }
        assert!(!authorized(None, "s3cret"));
    }
}
