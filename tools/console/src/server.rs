//! The console's web server: routing, the event stream, and the control requests.
//!
//! One thread per connection. `GET /events` streams a [`crate::state::Snapshot`] at the push
//! rate; each stream builds its own snapshots from the shared [`Display`] and writes them with a
//! write timeout, so a slow page only delays its own stream (it skips pushes and, once further
//! behind than the rings hold, trace points). The control routes (`POST /api/estop`, …) call
//! the supervisor's control socket directly on their own connection thread: they take no lock
//! before the request is answered, so neither a stuck page, a slow snapshot nor the bus thread
//! can delay an e-stop.

use std::io::{BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use exo_shared::clock;
use exo_supervisor::control::{Client, Request as ControlRequest, Response as ControlResponse};
use serde::Deserialize;

use crate::http::{self, HttpError, Request, Response};
use crate::state::{Cursor, Display};

/// The page: one HTML file with its script, embedded at build time.
pub const PAGE: &str = include_str!("page.html");
/// Event streams open at once.
pub const MAX_STREAMS: usize = 16;
/// Connections served at once (streams included).
pub const MAX_CONNECTIONS: usize = 128;
/// How long a request may take to arrive, and a write to drain.
pub const IO_TIMEOUT: Duration = Duration::from_secs(5);
/// Supervisor status poll: period and the longest wait for an answer.
pub const STATUS_PERIOD: Duration = Duration::from_millis(500);
pub const STATUS_TIMEOUT: Duration = Duration::from_secs(2);

/// What every connection thread shares.
pub struct Shared {
    pub display: Mutex<Display>,
    /// The supervisor's control socket.
    pub client: Client,
    /// Pushes per second per stream.
    pub rate_hz: f64,
    /// Host names accepted besides IP literals and `localhost`.
    pub allowed_hosts: Vec<String>,
    pub stop: AtomicBool,
    connections: AtomicUsize,
    streams: AtomicUsize,
}

impl Shared {
    pub fn new(display: Display, client: Client, rate_hz: f64, allowed_hosts: Vec<String>) -> Self {
        Self {
            display: Mutex::new(display),
            client,
            rate_hz,
            allowed_hosts,
            stop: AtomicBool::new(false),
            connections: AtomicUsize::new(0),
            streams: AtomicUsize::new(0),
        }
    }

    /// The display (a panicked holder leaves plain data behind, still fine to show).
    pub fn display(&self) -> MutexGuard<'_, Display> {
        self.display.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

/// A control action of the page.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    Estop,
    ClearEstop,
    Swap,
    Rollback,
    AbortSwap,
}

/// Where a request goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Route {
    Page,
    Events,
    /// One snapshot as JSON (scripts, debugging).
    Snapshot,
    /// A fresh `status` from the supervisor.
    Status,
    Control(Action),
}

const ROUTES: &[(&str, &str, Route)] = &[
    ("/", "GET", Route::Page),
    ("/index.html", "GET", Route::Page),
    ("/events", "GET", Route::Events),
    ("/api/snapshot", "GET", Route::Snapshot),
    ("/api/status", "GET", Route::Status),
    ("/api/estop", "POST", Route::Control(Action::Estop)),
    (
        "/api/clear-estop",
        "POST",
        Route::Control(Action::ClearEstop),
    ),
    ("/api/swap", "POST", Route::Control(Action::Swap)),
    ("/api/rollback", "POST", Route::Control(Action::Rollback)),
    ("/api/abort-swap", "POST", Route::Control(Action::AbortSwap)),
];

/// The route of `method` `path`: 404 for an unknown path, 405 (with `Allow`) for a known path
/// with another method.
pub fn route(method: &str, path: &str) -> Result<Route, Response> {
    match ROUTES.iter().find(|(p, _, _)| *p == path) {
        None => Err(Response::error(
            404,
            format!(
                "no such page {path:?}; the console serves {}",
                ROUTES
                    .iter()
                    .map(|(p, m, _)| format!("{m} {p}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )),
        Some((_, m, r)) if *m == method => Ok(*r),
        Some((p, m, _)) => Err(Response::error(
            405,
            format!("{method} {p} is not served: use {m} {p}"),
        )
        .with_header("Allow", *m)),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SwapBody {
    model: String,
    #[serde(default)]
    force: bool,
    #[serde(default)]
    shadow_frames: Option<u32>,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct RollbackBody {
    #[serde(default)]
    force: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NoFields {}

const SWAP_FORM: &str = r#"{"model": "/path/to/model.safetensors", "force": false}"#;

fn body_json<'a, T: Deserialize<'a>>(
    body: &'a [u8],
    path: &str,
    expected: &str,
) -> Result<T, Response> {
    serde_json::from_slice(body).map_err(|e| {
        Response::error(
            400,
            format!("{path}: bad JSON body: {e} (expected {expected})"),
        )
    })
}

fn is_blank(body: &[u8]) -> bool {
    body.iter().all(u8::is_ascii_whitespace)
}

/// The supervisor request of a control action. An e-stop takes any body (nothing may stand in
/// its way); the others are checked and a bad one gets a 400 naming the field.
pub fn control_request(action: Action, body: &[u8]) -> Result<ControlRequest, Response> {
    match action {
        Action::Estop => Ok(ControlRequest::Estop),
        Action::ClearEstop | Action::AbortSwap => {
            let path = if action == Action::ClearEstop {
                "/api/clear-estop"
            } else {
                "/api/abort-swap"
            };
            if !is_blank(body) {
                body_json::<NoFields>(body, path, "no body or {}")?;
            }
            Ok(if action == Action::ClearEstop {
                ControlRequest::ClearEstop
            } else {
                ControlRequest::AbortSwap
            })
        }
        Action::Rollback => {
            let b = if is_blank(body) {
                RollbackBody::default()
            } else {
                body_json::<RollbackBody>(body, "/api/rollback", r#"{"force": false} or no body"#)?
            };
            Ok(ControlRequest::Rollback { force: b.force })
        }
        Action::Swap => {
            if is_blank(body) {
                return Err(Response::error(
                    400,
                    format!("/api/swap needs a JSON body: {SWAP_FORM}"),
                ));
            }
            let b: SwapBody = body_json(body, "/api/swap", SWAP_FORM)?;
            if b.model.trim().is_empty() {
                return Err(Response::error(
                    400,
                    format!(
                        "/api/swap: field \"model\" is empty (expected a model file path: {SWAP_FORM})"
                    ),
                ));
            }
            Ok(ControlRequest::Swap {
                model: b.model.into(),
                force: b.force,
                shadow_frames: b.shadow_frames,
            })
        }
    }
}

/// The HTTP answer to a supervisor answer (or to the failure to get one).
pub fn control_response(
    result: &Result<ControlResponse, exo_supervisor::control::ControlError>,
) -> Response {
    match result {
        Ok(r) => Response::json(if r.ok { 200 } else { 409 }, r),
        Err(e) => Response::error(503, e.to_string()),
    }
}

/// Accepts connections until the process ends, one thread each.
pub fn serve(listener: TcpListener, shared: Arc<Shared>) {
    for stream in listener.incoming() {
        let stream = match stream {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!("accept: {e}");
                std::thread::sleep(Duration::from_millis(10));
                continue;
            }
        };
        if shared.connections.fetch_add(1, Ordering::SeqCst) >= MAX_CONNECTIONS {
            shared.connections.fetch_sub(1, Ordering::SeqCst);
            let _ = stream.set_write_timeout(Some(Duration::from_millis(200)));
            let _ = Response::error(
                503,
                format!("the console serves {MAX_CONNECTIONS} connections at once; try again"),
            )
            .write_to(&mut &stream);
            continue;
        }
        let sh = shared.clone();
        let spawned = std::thread::Builder::new()
            .name("http".into())
            .spawn(move || {
                handle(stream, &sh);
                sh.connections.fetch_sub(1, Ordering::SeqCst);
            });
        if let Err(e) = spawned {
            shared.connections.fetch_sub(1, Ordering::SeqCst);
            tracing::warn!("cannot start a connection thread: {e}");
        }
    }
}

fn handle(stream: TcpStream, shared: &Shared) {
    let _ = stream.set_read_timeout(Some(IO_TIMEOUT));
    let _ = stream.set_write_timeout(Some(IO_TIMEOUT));
    let _ = stream.set_nodelay(true);
    let req = match http::read_request(&mut BufReader::new(&stream)) {
        Ok(r) => r,
        Err(HttpError::Closed) | Err(HttpError::Io(_)) => return,
        Err(HttpError::Status { status, message }) => {
            tracing::debug!("refused a request: {status} {message}");
            let _ = Response::error(status, message).write_to(&mut &stream);
            return;
        }
    };
    let response = match respond(&req, shared) {
        Reply::Now(r) => r,
        Reply::Stream => return stream_events(stream, shared),
        Reply::Control(action, creq) => {
            // Straight to the supervisor: no lock, no other thread in between.
            let result = shared.client.request(&creq);
            let r = control_response(&result);
            let _ = r.write_to(&mut &stream);
            tracing::info!(?action, status = r.status, "control request from the page");
            if let Ok(ControlResponse {
                status: Some(s), ..
            }) = result
            {
                shared.display().set_supervisor(Ok(s), clock::now_ns());
            }
            return;
        }
    };
    let _ = response.write_to(&mut &stream);
}

/// What to do with a request.
pub enum Reply {
    Now(Response),
    Stream,
    Control(Action, ControlRequest),
}

/// Checks and routes one request (everything but the socket work).
pub fn respond(req: &Request, shared: &Shared) -> Reply {
    if let Some(host) = req.header("host")
        && !http::host_allowed(host, &shared.allowed_hosts)
    {
        return Reply::Now(Response::error(
            403,
            format!(
                "Host {host:?} is not accepted: open the console by IP address or localhost, or \
                 start it with --allow-host NAME"
            ),
        ));
    }
    let route = match route(&req.method, &req.path) {
        Ok(r) => r,
        Err(resp) => return Reply::Now(resp),
    };
    match route {
        Route::Page => Reply::Now(
            Response::new(200, "text/html; charset=utf-8", PAGE)
                .with_header("Content-Security-Policy", "frame-ancestors 'none'")
                .with_header("X-Frame-Options", "DENY"),
        ),
        Route::Events => Reply::Stream,
        Route::Snapshot => {
            let mut snap = shared
                .display()
                .snapshot(&mut Cursor::default(), clock::now_ns());
            snap.streams = shared.streams.load(Ordering::SeqCst);
            Reply::Now(Response::json(200, &snap))
        }
        Route::Status => {
            let result = shared
                .client
                .clone()
                .with_timeout(STATUS_TIMEOUT)
                .request(&ControlRequest::Status);
            Reply::Now(control_response(&result))
        }
        Route::Control(action) => {
            // Browsers send Origin with every POST: another site's page may not press buttons.
            if let Some(origin) = req.header("origin")
                && !http::same_origin(origin, req.header("host"))
            {
                return Reply::Now(Response::error(
                    403,
                    format!(
                        "{}: cross-origin request from {origin:?} refused (only the console's own \
                         page may send control requests)",
                        req.path
                    ),
                ));
            }
            match control_request(action, &req.body) {
                Ok(c) => Reply::Control(action, c),
                Err(resp) => Reply::Now(resp),
            }
        }
    }
}

fn stream_events(mut stream: TcpStream, shared: &Shared) {
    if shared.streams.fetch_add(1, Ordering::SeqCst) >= MAX_STREAMS {
        shared.streams.fetch_sub(1, Ordering::SeqCst);
        let _ = Response::error(
            503,
            format!("the console serves {MAX_STREAMS} event streams at once; close a page"),
        )
        .write_to(&mut stream);
        return;
    }
    let period = Duration::from_secs_f64(1.0 / shared.rate_hz);
    let mut cursor = Cursor::default();
    let mut next = Instant::now();
    let mut ok = stream.write_all(http::SSE_HEAD.as_bytes()).is_ok();
    while ok && !shared.stopping() {
        let mut snap = shared.display().snapshot(&mut cursor, clock::now_ns());
        snap.streams = shared.streams.load(Ordering::SeqCst);
        let json = serde_json::to_string(&snap).expect("snapshots serialise");
        // A page that does not read blocks only this thread, for at most IO_TIMEOUT; then the
        // stream is closed and the page's EventSource reconnects.
        ok = stream
            .write_all(http::sse_event("snapshot", &json).as_bytes())
            .is_ok();
        next += period;
        let now = Instant::now();
        if next <= now {
            next = now; // behind: skip the pushes that are due, send the latest next
        } else {
            std::thread::sleep(next - now);
        }
    }
    shared.streams.fetch_sub(1, Ordering::SeqCst);
}

/// Polls the supervisor's status every [`STATUS_PERIOD`] into the display until stopped.
pub fn status_loop(shared: &Shared) {
    let client = shared.client.clone().with_timeout(STATUS_TIMEOUT);
    while !shared.stopping() {
        let t = Instant::now();
        let result = match client.request(&ControlRequest::Status) {
            Ok(ControlResponse {
                status: Some(s), ..
            }) => Ok(s),
            Ok(r) => Err(format!("the supervisor gave no status: {}", r.message)),
            Err(e) => Err(e.to_string()),
        };
        shared.display().set_supervisor(result, clock::now_ns());
        std::thread::sleep(STATUS_PERIOD.saturating_sub(t.elapsed()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shared() -> Shared {
        Shared::new(
            Display::new(clock::now_ns(), 5.0),
            Client::new("/nonexistent/exo-console-test.sock"),
            25.0,
            vec![],
        )
    }

    fn req(raw: &str) -> Request {
        http::read_request(&mut BufReader::new(raw.as_bytes())).unwrap()
    }

    fn now(reply: Reply) -> Response {
        match reply {
            Reply::Now(r) => r,
            Reply::Stream => panic!("a stream"),
            Reply::Control(a, c) => panic!("a control request {a:?} {c:?}"),
        }
    }

    fn message(r: &Response) -> String {
        let v: serde_json::Value = serde_json::from_slice(&r.body).unwrap();
        v["message"].as_str().unwrap().to_string()
    }

    #[test]
    fn routes() {
        assert_eq!(route("GET", "/"), Ok(Route::Page));
        assert_eq!(route("GET", "/events"), Ok(Route::Events));
        assert_eq!(route("GET", "/api/status"), Ok(Route::Status));
        assert_eq!(
            route("POST", "/api/estop"),
            Ok(Route::Control(Action::Estop))
        );
        assert_eq!(
            route("POST", "/api/clear-estop"),
            Ok(Route::Control(Action::ClearEstop))
        );
        assert_eq!(route("POST", "/api/swap"), Ok(Route::Control(Action::Swap)));
        let e = route("GET", "/nope").unwrap_err();
        assert_eq!(e.status, 404);
        assert!(message(&e).contains("\"/nope\"") && message(&e).contains("POST /api/estop"));
        let e = route("GET", "/api/estop").unwrap_err();
        assert_eq!(e.status, 405);
        assert_eq!(e.headers, vec![("Allow", "POST".to_string())]);
        assert!(
            message(&e).contains("use POST /api/estop"),
            "{}",
            message(&e)
        );
    }

    #[test]
    fn control_bodies() {
        assert_eq!(
            control_request(Action::Estop, b"whatever the page sent"),
            Ok(ControlRequest::Estop),
            "an e-stop is never refused for its body"
        );
        assert_eq!(
            control_request(
                Action::Swap,
                br#"{"model":"/m/a.safetensors","force":true}"#
            ),
            Ok(ControlRequest::Swap {
                model: "/m/a.safetensors".into(),
                force: true,
                shadow_frames: None
            })
        );
        let e = control_request(Action::Swap, b"").unwrap_err();
        assert_eq!(e.status, 400);
        assert!(message(&e).contains("\"model\""), "{}", message(&e));
        let e = control_request(Action::Swap, br#"{"model":"  "}"#).unwrap_err();
        assert!(
            message(&e).contains("\"model\" is empty"),
            "{}",
            message(&e)
        );
        let e = control_request(Action::Swap, br#"{"model":"m","forse":true}"#).unwrap_err();
        assert_eq!(e.status, 400);
        assert!(message(&e).contains("forse"), "{}", message(&e));
        let e = control_request(Action::Swap, br#"{"model":"m","force":"yes"}"#).unwrap_err();
        assert!(message(&e).contains("column"), "{}", message(&e));
        assert_eq!(
            control_request(Action::Rollback, b""),
            Ok(ControlRequest::Rollback { force: false })
        );
        assert_eq!(
            control_request(Action::Rollback, br#"{"force":true}"#),
            Ok(ControlRequest::Rollback { force: true })
        );
        assert_eq!(
            control_request(Action::ClearEstop, b"{}"),
            Ok(ControlRequest::ClearEstop)
        );
        let e = control_request(Action::AbortSwap, br#"{"now":1}"#).unwrap_err();
        assert!(message(&e).contains("/api/abort-swap"), "{}", message(&e));
    }

    #[test]
    fn requests_are_checked_before_they_reach_the_supervisor() {
        let sh = shared();
        let r = now(respond(
            &req("GET / HTTP/1.1\r\nHost: 127.0.0.1:8088\r\n\r\n"),
            &sh,
        ));
        assert_eq!(r.status, 200);
        assert!(String::from_utf8_lossy(&r.body).contains("id=\"estop\""));
        let r = now(respond(
            &req("GET / HTTP/1.1\r\nHost: evil.example\r\n\r\n"),
            &sh,
        ));
        assert_eq!(r.status, 403, "DNS rebinding");
        assert!(message(&r).contains("--allow-host"));
        let r = now(respond(
            &req(
                "POST /api/estop HTTP/1.1\r\nHost: 127.0.0.1:1\r\nOrigin: http://evil.example\r\n\r\n",
            ),
            &sh,
        ));
        assert_eq!(r.status, 403, "cross-origin button press");
        assert!(matches!(
            respond(
                &req(
                    "POST /api/estop HTTP/1.1\r\nHost: 127.0.0.1:1\r\nOrigin: http://127.0.0.1:1\r\n\r\n"
                ),
                &sh
            ),
            Reply::Control(Action::Estop, ControlRequest::Estop)
        ));
        assert!(matches!(
            respond(&req("GET /events HTTP/1.1\r\n\r\n"), &sh),
            Reply::Stream
        ));
        let r = now(respond(&req("GET /api/snapshot HTTP/1.1\r\n\r\n"), &sh));
        assert_eq!(r.status, 200);
        let v: serde_json::Value = serde_json::from_slice(&r.body).unwrap();
        assert_eq!(v["estop"], "unknown");
    }

    #[test]
    fn without_a_supervisor_status_and_buttons_say_so() {
        let sh = shared();
        let r = now(respond(&req("GET /api/status HTTP/1.1\r\n\r\n"), &sh));
        assert_eq!(r.status, 503);
        assert!(message(&r).contains("cannot reach the supervisor's control socket"));
        let r = control_response(&sh.client.request(&ControlRequest::Estop));
        assert_eq!(r.status, 503);
        assert!(
            message(&r).contains("exo-console-test.sock"),
            "{}",
            message(&r)
        );
        let ok = control_response(&Ok(ControlResponse::ok("e-stop latched")));
        assert_eq!(ok.status, 200);
        let refused = control_response(&Ok(ControlResponse::error("no swap in progress")));
        assert_eq!(refused.status, 409);
        assert_eq!(message(&refused), "no swap in progress");
    }
}
