//! `--policy ws://HOST:PORT`: any server speaking openpi's websocket protocol as a [`Policy`].

use std::net::{TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use geopredict_policy::{Policy, PolicyObservation, PolicyOutput};
use rmpv::Value;
use tungstenite::client::IntoClientRequest;
use tungstenite::{Message, WebSocket};

use super::{parse_response, request, wire};

/// How the client talks to its server.
#[derive(Debug, Clone)]
pub struct ClientSettings {
    /// `ws://host:port` (a path is kept).
    pub url: String,
    /// Sent as `Authorization: Api-Key KEY`, as openpi's client does.
    pub api_key: Option<String>,
    /// Longest wait for one response.
    pub request_timeout: Duration,
    /// Longest wait for a server to accept a connection (retried with backoff meanwhile).
    pub connect_wait: Duration,
}

pub struct RemotePolicy {
    settings: ClientSettings,
    conn: Option<WebSocket<TcpStream>>,
    /// The server's metadata frame (a msgpack map; openpi's servers often send `{}`).
    pub metadata: Value,
}

impl RemotePolicy {
    /// Connects, waiting up to `connect_wait` for the server to come up.
    pub fn connect(settings: ClientSettings) -> Result<Self> {
        let (conn, metadata) = connect_with_backoff(&settings)?;
        Ok(Self { settings, conn: Some(conn), metadata })
    }

    /// What the run folder records as the checkpoint hash: the `checkpoint_hash` the server
    /// announces (ours: the content hash of its checkpoint, as an in-process run records), else
    /// sha256 (12 hex) of the whole metadata frame.
    pub fn metadata_hash(&self) -> String {
        use sha2::{Digest, Sha256};
        if let Some(h) = wire::get(&self.metadata, "checkpoint_hash").and_then(Value::as_str) {
            return h.to_string();
        }
        Sha256::digest(wire::encode(&self.metadata)).iter().take(6).map(|b| format!("{b:02x}")).collect()
    }

    /// One request. `Ok(None)`: the connection dropped (worth one resend on a new one);
    /// `Err`: the server failed, timed out or answered garbage.
    fn round_trip(&mut self, body: &[u8]) -> Result<Option<Vec<Vec<f32>>>> {
        if self.conn.is_none() {
            let (conn, metadata) = connect_with_backoff(&self.settings)?;
            self.conn = Some(conn);
            self.metadata = metadata;
        }
        let ws = self.conn.as_mut().expect("connected above");
        let url = &self.settings.url;
        let reply = match ws.send(Message::Binary(body.to_vec().into())) {
            Err(_) => None,
            Ok(()) => loop {
                match ws.read() {
                    Ok(Message::Binary(b)) => break Some(b),
                    Ok(Message::Text(t)) => {
                        self.conn = None;
                        bail!("the policy server at {url} failed: {}", t.trim_end())
                    }
                    Ok(Message::Close(_)) => break None,
                    Ok(_) => continue, // ping / pong
                    Err(tungstenite::Error::Io(e)) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                        self.conn = None;
                        bail!("the policy server at {url} did not answer within {} s (--server-timeout)", self.settings.request_timeout.as_secs_f64())
                    }
                    Err(_) => break None,
                }
            },
        };
        match reply {
            Some(bytes) => parse_response(&wire::decode(&bytes)?).map(Some).with_context(|| format!("the policy server at {url} sent a malformed response")),
            None => {
                self.conn = None;
                Ok(None)
            }
        }
    }
}

impl Drop for RemotePolicy {
    /// Closes with a close handshake (a server logs a dropped TCP connection as an error),
    /// waiting at most 2 s for the server's reply.
    fn drop(&mut self) {
        if let Some(mut ws) = self.conn.take() {
            let _ = ws.get_ref().set_read_timeout(Some(Duration::from_secs(2)));
            if ws.close(None).is_ok() {
                while ws.read().is_ok() {}
            }
        }
    }
}

/// Why a connection attempt failed: worth retrying (nothing listening yet) or not.
enum ConnectError {
    Retry(anyhow::Error),
    /// The server answered and refused (HTTP 4xx: a wrong API key, a wrong path).
    Refused(anyhow::Error),
}

impl<E: Into<anyhow::Error>> From<E> for ConnectError {
    fn from(e: E) -> Self {
        ConnectError::Retry(e.into())
    }
}

fn connect_once(settings: &ClientSettings) -> std::result::Result<(WebSocket<TcpStream>, Value), ConnectError> {
    let refused = |e: anyhow::Error| ConnectError::Refused(e);
    let mut req = settings.url.as_str().into_client_request().map_err(|e| refused(anyhow::anyhow!("{} is not a ws://HOST:PORT address: {e}", settings.url)))?;
    if let Some(key) = &settings.api_key {
        let value = format!("Api-Key {key}").parse().map_err(|_| refused(anyhow::anyhow!("the API key is not a valid header value")))?;
        req.headers_mut().insert("Authorization", value);
    }
    let uri = req.uri().clone();
    if uri.scheme_str() != Some("ws") {
        return Err(refused(anyhow::anyhow!("{}: only ws:// addresses are supported (no TLS)", settings.url)));
    }
    let host = uri.host().ok_or_else(|| refused(anyhow::anyhow!("no host in {}", settings.url)))?;
    let port = uri.port_u16().unwrap_or(80);
    let addr = (host, port).to_socket_addrs()?.next().with_context(|| format!("{host} does not resolve"))?;
    let stream = TcpStream::connect_timeout(&addr, Duration::from_secs(5))?;
    stream.set_read_timeout(Some(settings.request_timeout))?;
    stream.set_nodelay(true)?;
    let (mut ws, _) = match tungstenite::client::client(req, stream) {
        Ok(c) => c,
        Err(tungstenite::HandshakeError::Failure(tungstenite::Error::Http(r))) if r.status().is_client_error() => {
            let hint = if r.status().as_u16() == 401 || r.status().as_u16() == 403 { " (check --api-key)" } else { "" };
            return Err(ConnectError::Refused(anyhow::anyhow!("the policy server at {} refused the connection: HTTP {}{hint}", settings.url, r.status())));
        }
        Err(e) => return Err(anyhow::anyhow!("websocket handshake failed: {e}").into()),
    };
    let metadata = match ws.read()? {
        Message::Binary(b) => wire::decode(&b).map_err(|e| refused(e.context("the server's metadata frame is not msgpack")))?,
        other => return Err(refused(anyhow::anyhow!("expected the server's metadata frame, got {other:?}"))),
    };
    Ok((ws, metadata))
}

/// openpi's client retries every 5 s forever; this backs off 0.5, 1, 2, 4, 5, 5 ... s and gives
/// up after `connect_wait` with one line saying what to do.
fn connect_with_backoff(settings: &ClientSettings) -> Result<(WebSocket<TcpStream>, Value)> {
    let start = Instant::now();
    let mut delay = Duration::from_millis(500);
    let mut told = false;
    loop {
        match connect_once(settings) {
            Ok(c) => return Ok(c),
            Err(ConnectError::Refused(e)) => return Err(e),
            Err(ConnectError::Retry(e)) if start.elapsed() + delay > settings.connect_wait => {
                bail!(
                    "no policy server answered at {} within {} s (last: {e:#}); start one (openpi's serve_policy.py, or `geopredict-eval serve`) or fix --policy",
                    settings.url,
                    settings.connect_wait.as_secs()
                )
            }
            Err(ConnectError::Retry(e)) => {
                if !told {
                    eprintln!("waiting for the policy server at {} ({e:#})", settings.url);
                    told = true;
                }
                std::thread::sleep(delay);
                delay = (delay * 2).min(Duration::from_secs(5));
            }
        }
    }
}

impl Policy for RemotePolicy {
    fn name(&self) -> &str {
        &self.settings.url
    }

    /// One request per observation, in order, on one connection (openpi's protocol has no
    /// batches; a server may batch requests from several connections). A dropped connection
    /// is reopened once and the request resent: requests carry their noise seed, so a resend
    /// gives the same chunk.
    fn infer(&mut self, batch: &[PolicyObservation]) -> Result<Vec<PolicyOutput>> {
        batch
            .iter()
            .map(|obs| {
                let body = wire::encode(&request(obs));
                let actions = match self.round_trip(&body)? {
                    Some(a) => a,
                    None => self.round_trip(&body)?.with_context(|| format!("the policy server at {} dropped the connection twice", self.settings.url))?,
                };
                Ok(PolicyOutput { actions, predictions: None })
            })
            .collect()
    }
}
