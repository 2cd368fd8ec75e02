//! The server: a WebSocket at `/` in openpi's framing (metadata first, then one reply
//! map per observation frame), and HTTP on the same port: `GET /healthz`, `GET
//! /metadata` (JSON), `POST /act` (a msgpack observation, answered in msgpack).

use crate::codec::{ErrorKind, WireError};
use crate::config::ServeConfig;
use crate::message::{decode_observation, encode_error};
use crate::worker::Queue;
use axum::Router;
use axum::body::Bytes;
use axum::extract::State;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::response::IntoResponse;
use axum::routing::{get, post};
use bridgevla_geom::{Bounds, Vec3};
use bridgevla_policy::Policy;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// The protocol's version, sent in the metadata.
pub const PROTOCOL_VERSION: u32 = 1;

/// What every connection shares.
struct Shared {
    queue: Queue,
    max_bytes: usize,
    metadata: serde_json::Value,
    stop: watch::Receiver<bool>,
}

impl Shared {
    /// The reply to one observation frame.
    async fn handle(&self, frame: &[u8]) -> Vec<u8> {
        match decode_observation(frame, self.max_bytes) {
            Ok(o) => self.run(o).await,
            Err(e) => encode_error(&e),
        }
    }

    /// The reply to an observation parsed from a JSON body of `len` bytes.
    async fn handle_value(&self, value: &rmpv::Value, len: usize) -> Vec<u8> {
        let decoded = crate::message::check_size(len, self.max_bytes)
            .and_then(|()| crate::message::decode_observation_value(value, self.max_bytes));
        match decoded {
            Ok(o) => self.run(o).await,
            Err(e) => encode_error(&e),
        }
    }

    async fn run(&self, observation: crate::message::ObservationMessage) -> Vec<u8> {
        match self.queue.submit(observation) {
            Ok(reply) => reply.await.unwrap_or_else(|_| {
                encode_error(&WireError::new(
                    ErrorKind::Policy,
                    "the model worker stopped",
                ))
            }),
            Err(busy) => busy,
        }
    }
}

/// The metadata a client receives on connecting (and `GET /metadata` returns).
fn metadata(policy: &Policy, model: &str, config: &ServeConfig) -> serde_json::Value {
    let bounds = &policy.preparer.bounds;
    let (min, max) = (bounds.min(), bounds.max());
    // f32 metres shown as the decimals they were written as (-0.3, not -0.30000001).
    let metres = |x: f32| (f64::from(x) * 1e6).round() / 1e6;
    let bounds_array = [min.x, min.y, min.z, max.x, max.y, max.z].map(metres);
    let trained = policy.model.config().bridgevla.trained_on.as_ref();
    serde_json::json!({
        "protocol_version": PROTOCOL_VERSION,
        "model": model,
        "view_size": policy.preparer.renderer.size(),
        "bounds": bounds_array,
        "cameras": trained.map(|t| t.cameras.clone()).unwrap_or_default(),
        "camera_size": trained.map(|t| t.camera_size),
        "action_layout": ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper_open", "ignore_collisions"],
        "needs_actions_taken": policy.model.config().bridgevla.step_prompt,
        "max_message_bytes": config.max_message_bytes,
        "max_batch": config.max_batch,
    })
}

/// A running server.
pub struct Server {
    pub addr: SocketAddr,
    stop: Arc<watch::Sender<bool>>,
    thread: std::thread::JoinHandle<std::io::Result<()>>,
}

impl Server {
    /// Loads nothing (the policy is given), binds `config.host:config.port` (port 0: any
    /// free one) and serves on its own threads until [`Server::stop`] or, with
    /// `on_signals`, SIGINT or SIGTERM; requests in flight are finished first.
    pub fn start(
        mut policy: Policy,
        model: &str,
        config: &ServeConfig,
        on_signals: bool,
    ) -> std::io::Result<Self> {
        config.check().map_err(std::io::Error::other)?;
        if let Some([x0, y0, z0, x1, y1, z1]) = config.bounds {
            policy.preparer.bounds = Bounds::new(Vec3::new(x0, y0, z0), Vec3::new(x1, y1, z1))
                .map_err(|e| std::io::Error::other(format!("bounds: {e}")))?;
        }
        let metadata = metadata(&policy, model, config);
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()?;
        let listener = runtime.block_on(tokio::net::TcpListener::bind((
            config.host.as_str(),
            config.port,
        )))?;
        let addr = listener.local_addr()?;
        let (stop, stop_rx) = watch::channel(false);
        let stop = Arc::new(stop);
        let shared = Arc::new(Shared {
            queue: Queue::start(
                policy,
                config.queue,
                config.max_batch,
                Duration::from_millis(config.max_wait_ms),
            ),
            max_bytes: config.max_message_bytes,
            metadata,
            stop: stop_rx.clone(),
        });
        // Bodies up to twice the limit are read and answered "too_large" (axum's own
        // default would refuse anything over 2 MB with a bare 413).
        let body_cap = config.max_message_bytes.saturating_mul(2);
        let app = Router::new()
            .route("/", get(websocket))
            .route("/healthz", get(|| async { "ok" }))
            .route("/metadata", get(metadata_json))
            .route("/act", post(act_http))
            .layer(axum::extract::DefaultBodyLimit::max(body_cap))
            .with_state(shared);
        let stopper = stop.clone();
        let thread = std::thread::spawn(move || {
            runtime.block_on(async move {
                let shutdown = async move {
                    let mut stop_rx = stop_rx;
                    if on_signals {
                        tokio::select! {
                            _ = stop_rx.wait_for(|s| *s) => {},
                            _ = signal() => {},
                        }
                    } else {
                        let _ = stop_rx.wait_for(|s| *s).await;
                    }
                    // Open WebSockets end after the request they are on.
                    let _ = stopper.send(true);
                };
                axum::serve(listener, app)
                    .with_graceful_shutdown(shutdown)
                    .await
            })
        });
        Ok(Self { addr, stop, thread })
    }

    /// Stops accepting, finishes the requests in flight and returns.
    pub fn stop(self) -> std::io::Result<()> {
        let _ = self.stop.send(true);
        self.wait()
    }

    /// Waits until the server has stopped (after a signal, with `on_signals`).
    pub fn wait(self) -> std::io::Result<()> {
        self.thread
            .join()
            .map_err(|_| std::io::Error::other("the server thread panicked"))?
    }
}

/// SIGINT or (on Unix) SIGTERM.
async fn signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        if let Ok(mut term) = signal(SignalKind::terminate()) {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {},
                _ = term.recv() => {},
            }
            return;
        }
    }
    let _ = tokio::signal::ctrl_c().await;
}

async fn websocket(ws: WebSocketUpgrade, State(shared): State<Arc<Shared>>) -> impl IntoResponse {
    // Frames up to twice the limit are read and answered "too_large"; larger ones end
    // the connection (they are not read into memory).
    let cap = shared.max_bytes.saturating_mul(2);
    ws.max_message_size(cap)
        .max_frame_size(cap)
        .on_upgrade(move |socket| connection(socket, shared))
}

/// One client: the metadata, then a reply per frame until it leaves or the server stops.
async fn connection(mut socket: WebSocket, shared: Arc<Shared>) {
    let hello = crate::message::json_to_msgpack(&shared.metadata);
    if socket.send(Message::Binary(hello.into())).await.is_err() {
        return;
    }
    let mut stop = shared.stop.clone();
    loop {
        let received = tokio::select! {
            m = socket.recv() => m,
            _ = stop.wait_for(|s| *s) => break,
        };
        let reply = match received {
            Some(Ok(Message::Binary(frame))) => shared.handle(&frame).await,
            Some(Ok(Message::Text(_))) => encode_error(&WireError::new(
                ErrorKind::NotMsgpack,
                "send observations as binary msgpack frames, not text",
            )),
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
            Some(Ok(Message::Close(_))) | Some(Err(_)) | None => break,
        };
        if socket.send(Message::Binary(reply.into())).await.is_err() {
            break;
        }
    }
}

async fn metadata_json(State(shared): State<Arc<Shared>>) -> impl IntoResponse {
    axum::Json(shared.metadata.clone())
}

/// `POST /act`: a msgpack body, or a JSON one (arrays as nested lists), answered in kind.
async fn act_http(
    State(shared): State<Arc<Shared>>,
    headers: axum::http::HeaderMap,
    body: Bytes,
) -> axum::response::Response {
    use axum::http::header::CONTENT_TYPE;
    let json = headers
        .get(CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|t| t.starts_with("application/json"));
    if !json {
        let reply = shared.handle(&body).await;
        return ([(CONTENT_TYPE, "application/msgpack")], reply).into_response();
    }
    let reply = match serde_json::from_slice::<serde_json::Value>(&body) {
        Ok(value) => {
            let value = crate::message::json_to_value(&value);
            shared.handle_value(&value, body.len()).await
        }
        Err(e) => encode_error(&WireError::new(
            ErrorKind::WrongType,
            format!("not JSON: {e}"),
        )),
    };
    axum::Json(crate::message::reply_to_json(&reply)).into_response()
}
