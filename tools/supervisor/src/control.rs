//! The supervisor's control socket: swap, rollback, e-stop, restart and status, from `exo-ctl`,
//! the operator console or a test.
//!
//! A Unix stream socket owned by the supervisor, one JSON object per line each way: the client
//! writes a [`Request`] and reads one [`Response`]. The socket lives in a directory only its
//! owner can enter (`0700`, checked before binding: owned by us, not a symlink, no group or
//! other bits) and is itself `0600`, so another local user can neither connect nor replace it
//! (see docs/architecture.md, "Access").
//!
//! Every request carries the **per-run token**: 32 hex digits from the OS's random generator,
//! written `0600` next to the socket ([`token_path`]: `<socket>.token`) when the supervisor
//! starts. A request without it, or with another, is refused (and logged), never executed: a
//! process that can reach the socket but not read the token (e.g. a web page through the
//! console) cannot act. [`Client`] reads the token and sends it by itself.
//!
//! Path: `[supervisor] control_socket` of the pipeline file, else [`default_socket_path`] of the
//! bus prefix: `<runtime dir>/<prefix>control.sock`, the runtime directory being
//! `$RUNTIME_DIRECTORY` (systemd's `RuntimeDirectory=`), else `$XDG_RUNTIME_DIR/exo`, else
//! `/run/exo` when it exists and is ours (the unit's runtime directory, seen from an operator's
//! shell), else `/tmp/exo-<uid>`.
//!
//! The server side ([`Server`]) accepts on its own thread and hands each request to the thread
//! that owns the [`crate::Supervisor`] ([`Server::next`]), which answers it between polls; a
//! request that arrives while the supervisor sleeps wakes it at once. An e-stop (and a status)
//! is answered even while the supervisor is busy restarting or stopping a service; other
//! requests wait for it, and one whose client gave up meanwhile (disconnected, or not answered
//! within [`ANSWER_TIMEOUT`]) is dropped, not executed later ([`Pending::claim`]).
//!
//! ```text
//! → {"cmd":"estop","token":"4f0c…"}
//! ← {"ok":true,"message":"e-stop latched: motors zeroed (…)","motors_zeroed":true,"status":{…}}
//! ```

use std::io::{BufRead, BufReader, Read, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

/// Longest request line the server reads (a model path fits many times over).
pub const MAX_LINE: usize = 64 * 1024;
/// How long the server waits for the supervisor to take up a request before dropping it and
/// telling the client it is busy.
pub const ANSWER_TIMEOUT: Duration = Duration::from_secs(5);
/// How often a connection's thread looks whether its client is still there.
const CLIENT_CHECK: Duration = Duration::from_millis(50);
/// Hex digits of the per-run token.
pub const TOKEN_HEX_LEN: usize = 32;
/// The field of a request line that carries the token.
pub const TOKEN_FIELD: &str = "token";

/// What a client asks the supervisor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Request {
    /// Services, predictors, swap progress, e-stop state.
    Status,
    /// Start a new predictor with `model` in shadow, compare it with the active one, hand over
    /// at a frame boundary. `force` skips the agreement gate (not the model checks).
    Swap {
        model: PathBuf,
        #[serde(default)]
        force: bool,
        /// Frames to compare in shadow before the handover (default: the pipeline's).
        #[serde(default)]
        shadow_frames: Option<u32>,
    },
    /// Swap back to the model that was active before the last swap.
    Rollback {
        #[serde(default)]
        force: bool,
    },
    /// Abandon a swap in progress (the candidate is stopped; the active predictor stays).
    AbortSwap,
    /// Emergency stop: the actuator zeroes the motors and sends no assist until cleared.
    Estop,
    /// Clear the emergency stop; the actuator resumes on fresh predictions.
    ClearEstop,
    /// Stop and start one service.
    Restart { service: String },
}

impl Request {
    /// The `cmd` of the request, for logs.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Status => "status",
            Self::Swap { .. } => "swap",
            Self::Rollback { .. } => "rollback",
            Self::AbortSwap => "abort-swap",
            Self::Estop => "estop",
            Self::ClearEstop => "clear-estop",
            Self::Restart { .. } => "restart",
        }
    }

    /// Requests answered at once even while the supervisor is busy (restarting or stopping a
    /// service): the e-stop, and the status (quick, read-only).
    pub fn is_urgent(&self) -> bool {
        matches!(self, Self::Estop | Self::Status)
    }
}

/// The supervisor's answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Response {
    pub ok: bool,
    /// One line for a human.
    pub message: String,
    /// With `status` (and after every other request, the state it left).
    #[serde(default)]
    pub status: Option<StatusReport>,
    /// Only for `estop`: whether the actuator reported the motors zeroed (its STOPPED, then the
    /// board's STOP_ACKED) within [`crate::supervisor::ESTOP_CONFIRM_TIMEOUT`]. The e-stop is
    /// latched either way (`ok`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motors_zeroed: Option<bool>,
}

impl Response {
    pub fn ok(message: impl Into<String>) -> Self {
        Self {
            ok: true,
            message: message.into(),
            status: None,
            motors_zeroed: None,
        }
    }

    pub fn error(message: impl Into<String>) -> Self {
        Self {
            ok: false,
            message: message.into(),
            status: None,
            motors_zeroed: None,
        }
    }

    pub fn with_status(mut self, status: StatusReport) -> Self {
        self.status = Some(status);
        self
    }
}

/// Everything `status` reports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusReport {
    pub uptime_s: f64,
    pub bus_prefix: String,
    pub services: Vec<ServiceReport>,
    /// E-stop latched.
    pub estop: bool,
    /// Why it is latched (an operator's e-stop, restored after a restart, an unclean exit of
    /// the previous supervisor…); `None` when it is not.
    #[serde(default)]
    pub estop_reason: Option<String>,
    /// The swappable predictor service, if the pipeline has one.
    pub predictor: Option<PredictorReport>,
}

/// One service.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ServiceReport {
    pub name: String,
    /// `starting`, `running`, `backoff`, `stopped`, `failed`.
    pub state: String,
    pub pid: Option<u32>,
    pub starts: u32,
    pub restarts: u32,
    pub uptime_s: Option<f64>,
    /// How the last process ended (`exit status: 1`, `signal: 9 (SIGKILL)`), if one did.
    pub last_exit: Option<String>,
}

/// The predictor service and its swaps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PredictorReport {
    pub service: String,
    /// The active model: a file, or `bundled` for the one built into `exo-predict`.
    pub model: String,
    /// Earlier models, most recent last (`rollback` returns to the last one).
    pub previous: Vec<String>,
    pub swaps: u32,
    pub rollbacks: u32,
    /// The hot standby's pid once it is ready (`[swap] standby = true`).
    #[serde(default)]
    pub standby_pid: Option<u32>,
    /// Times a standby was promoted after the active predictor ended.
    #[serde(default)]
    pub takeovers: u32,
    /// The swap in progress, or the last one.
    pub swap: Option<SwapReport>,
}

/// A swap: where it is and how well the candidate agrees with the active predictor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SwapReport {
    /// `starting`, `shadow`, `handover`, `done`, `refused`, `aborted`, `failed`.
    pub phase: String,
    pub model: String,
    pub candidate_pid: Option<u32>,
    /// First frame of the new predictor (handover and done).
    pub from_frame: Option<u64>,
    pub agreement: Agreement,
    /// What happened, for a human (the refusal's reason, the handover frame…).
    pub message: String,
    pub rollback: bool,
}

/// Agreement of the candidate with the active predictor over the predictions both made for the
/// same future frame (frame index + horizon).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Agreement {
    /// Frames with a prediction from both.
    pub frames: u64,
    /// Mean absolute difference of the predicted force over the cells both predict, in N.
    pub mae_n: Option<f64>,
    /// Largest per-frame mean absolute difference, in N.
    pub max_n: Option<f64>,
    /// Fraction of frames × feet on which both give the same phase.
    pub phase_agreement: Option<f64>,
    /// Swing onsets (assist instants) of the active predictor the candidate also has within
    /// 3 frames.
    pub onsets_matched: u64,
    pub onsets_active: u64,
    /// Mean |frame difference| of the matched onsets, in ms.
    pub onset_diff_ms: Option<f64>,
    /// The gate the handover needs (from the pipeline), in N.
    pub gate_mae_n: f64,
}

/// A control request that could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    #[error(
        "cannot reach the supervisor's control socket {path}: {source_error} (is the pipeline running \
         with this bus prefix? `exo-ctl --socket` or EXO_BUS_PREFIX select another)"
    )]
    Connect {
        path: PathBuf,
        // Shown in the message, so not a `#[source]` (a report would print it twice).
        source_error: std::io::Error,
    },
    #[error("control socket {path}: {source_error}")]
    Io {
        path: PathBuf,
        source_error: std::io::Error,
    },
    #[error("control socket {path}: the supervisor closed the connection without an answer")]
    NoAnswer { path: PathBuf },
    #[error("control socket {path}: unreadable answer: {detail}")]
    BadAnswer { path: PathBuf, detail: String },
    #[error("cannot create the control socket {path}: {detail}")]
    Bind { path: PathBuf, detail: String },
    #[error(
        "control token {path}: {detail} (the supervisor writes it next to its socket at start; \
         only its user can read it)"
    )]
    Token { path: PathBuf, detail: String },
}

/// The per-run token file of the supervisor answering on `socket`: `<socket>.token`.
pub fn token_path(socket: &Path) -> PathBuf {
    let mut s = socket.as_os_str().to_owned();
    s.push(".token");
    PathBuf::from(s)
}

/// Reads the per-run token of the supervisor answering on `socket` (what [`Client`] sends).
pub fn read_token(socket: &Path) -> Result<String, ControlError> {
    let path = token_path(socket);
    let text = std::fs::read_to_string(&path).map_err(|e| ControlError::Token {
        path: path.clone(),
        detail: e.to_string(),
    })?;
    let token = text.trim();
    if token.len() != TOKEN_HEX_LEN || !token.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(ControlError::Token {
            path,
            detail: format!(
                "expected {TOKEN_HEX_LEN} hex digits, found {} bytes",
                text.len()
            ),
        });
    }
    Ok(token.to_string())
}

/// A fresh token: [`TOKEN_HEX_LEN`] hex digits from the OS's random generator.
fn new_token() -> Result<String, String> {
    let mut bytes = [0u8; TOKEN_HEX_LEN / 2];
    getrandom::fill(&mut bytes).map_err(|e| format!("the OS random generator failed: {e}"))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// Equality that takes the same time wherever the first difference is.
fn same_token(a: &str, b: &str) -> bool {
    a.len() == b.len()
        && a.bytes()
            .zip(b.bytes())
            .fold(0u8, |acc, (x, y)| acc | (x ^ y))
            == 0
}

/// The request line `req` carries on the wire, with `token`.
pub fn request_line(req: &Request, token: &str) -> String {
    let mut v = serde_json::to_value(req).expect("requests serialise");
    if let Some(o) = v.as_object_mut() {
        o.insert(TOKEN_FIELD.into(), serde_json::Value::String(token.into()));
    }
    let mut line = v.to_string();
    line.push('\n');
    line
}

/// The socket of the pipeline with bus prefix `prefix` when the pipeline file names none.
pub fn default_socket_path(prefix: &str) -> PathBuf {
    runtime_dir().join(format!("{prefix}control.sock"))
}

/// Removes the default control socket of bus `prefix` and its token, as a SIGKILLed supervisor
/// leaves them (a supervisor that stops removes its own). Only when no supervisor of the prefix
/// runs.
pub fn remove_stale_socket(prefix: &str) {
    let socket = default_socket_path(prefix);
    let _ = std::fs::remove_file(token_path(&socket));
    let _ = std::fs::remove_file(socket);
}

/// The directory of the default socket: `$RUNTIME_DIRECTORY` (systemd's `RuntimeDirectory=`),
/// else `$XDG_RUNTIME_DIR/exo`, else `/run/exo` if it is a directory of ours (the unit's
/// runtime directory, seen from an operator's shell), else `/tmp/exo-<uid>`.
pub fn runtime_dir() -> PathBuf {
    let var = |k: &str| std::env::var_os(k).filter(|d| !d.is_empty());
    if let Some(d) = var("RUNTIME_DIRECTORY") {
        let s = d.to_string_lossy().into_owned();
        return PathBuf::from(s.split(':').next().unwrap_or(&s));
    }
    if let Some(d) = var("XDG_RUNTIME_DIR") {
        return PathBuf::from(d).join("exo");
    }
    // SAFETY: getuid has no preconditions and cannot fail.
    let uid = unsafe { libc::getuid() };
    let run = Path::new("/run/exo");
    if std::fs::symlink_metadata(run).is_ok_and(|m| m.is_dir() && m.uid() == uid) {
        return run.to_path_buf();
    }
    PathBuf::from(format!("/tmp/exo-{uid}"))
}

/// Refuses a socket directory another user could reach into: it must be a real directory (not
/// a symlink), owned by us, with no group or other permission bits.
pub fn check_socket_dir(dir: &Path) -> Result<(), String> {
    let m = std::fs::symlink_metadata(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    if m.file_type().is_symlink() {
        return Err(format!(
            "{} is a symbolic link: refusing to put the control socket behind it (remove it, \
             or name a real directory in [supervisor] control_socket)",
            dir.display()
        ));
    }
    if !m.is_dir() {
        return Err(format!("{} is not a directory", dir.display()));
    }
    // SAFETY: getuid has no preconditions and cannot fail.
    let uid = unsafe { libc::getuid() };
    if m.uid() != uid {
        return Err(format!(
            "{} belongs to uid {}, not to us (uid {uid}): another user could replace the socket; \
             refusing",
            dir.display(),
            m.uid()
        ));
    }
    let mode = m.mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(format!(
            "{} has mode {mode:04o}, expected 0700 (no access for group or others): `chmod 700 \
             {}`",
            dir.display(),
            dir.display()
        ));
    }
    Ok(())
}

/// A client of one supervisor.
#[derive(Debug, Clone)]
pub struct Client {
    path: PathBuf,
    timeout: Duration,
}

impl Client {
    /// A client for the socket at `path` (nothing is connected until a request).
    pub fn new(path: impl Into<PathBuf>) -> Self {
        Self {
            path: path.into(),
            timeout: ANSWER_TIMEOUT + Duration::from_secs(1),
        }
    }

    /// A client for the default socket of bus prefix `prefix`.
    pub fn for_prefix(prefix: &str) -> Self {
        Self::new(default_socket_path(prefix))
    }

    /// Longest wait for an answer.
    pub fn with_timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Sends `req` and waits for the answer (one connection per request).
    pub fn request(&self, req: &Request) -> Result<Response, ControlError> {
        let io = |source_error| ControlError::Io {
            path: self.path.clone(),
            source_error,
        };
        let mut stream =
            UnixStream::connect(&self.path).map_err(|source_error| ControlError::Connect {
                path: self.path.clone(),
                source_error,
            })?;
        // Read at each request: a restarted supervisor has a new token.
        let token = read_token(&self.path)?;
        stream.set_read_timeout(Some(self.timeout)).map_err(io)?;
        stream.set_write_timeout(Some(self.timeout)).map_err(io)?;
        let line = request_line(req, &token);
        stream.write_all(line.as_bytes()).map_err(io)?;
        let mut answer = String::new();
        BufReader::new(&stream)
            .take(MAX_LINE as u64)
            .read_line(&mut answer)
            .map_err(io)?;
        if answer.trim().is_empty() {
            return Err(ControlError::NoAnswer {
                path: self.path.clone(),
            });
        }
        serde_json::from_str(&answer).map_err(|e| ControlError::BadAnswer {
            path: self.path.clone(),
            detail: e.to_string(),
        })
    }
}

const WAITING: u8 = 0;
const TAKEN: u8 = 1;
const GAVE_UP: u8 = 2;

/// A request waiting for the supervisor's answer.
pub struct Pending {
    pub request: Request,
    reply: mpsc::SyncSender<Response>,
    /// WAITING → TAKEN (the supervisor carries it out) or → GAVE_UP (the client went away or
    /// was told the supervisor is busy): whichever comes first.
    state: Arc<AtomicU8>,
}

impl Pending {
    /// A request made in process (no socket; its answer goes to `reply`).
    pub fn new(request: Request) -> (Self, mpsc::Receiver<Response>) {
        let (reply, rx) = mpsc::sync_channel(1);
        (
            Self {
                request,
                reply,
                state: Arc::new(AtomicU8::new(WAITING)),
            },
            rx,
        )
    }

    /// Takes the request up for execution: `false` if its client gave up meanwhile (then it
    /// must be dropped, not executed).
    pub fn claim(&self) -> bool {
        self.state
            .compare_exchange(WAITING, TAKEN, Ordering::AcqRel, Ordering::Acquire)
            .is_ok()
            || self.state.load(Ordering::Acquire) == TAKEN
    }

    /// Whether its client gave up (disconnected, or was answered "busy").
    pub fn client_gave_up(&self) -> bool {
        self.state.load(Ordering::Acquire) == GAVE_UP
    }

    /// Sends the answer back (a client that went away is ignored).
    pub fn reply(self, response: Response) {
        let _ = self.reply.try_send(response);
    }
}

/// What the supervisor's thread waits on in [`Server::next`].
enum Msg {
    /// A client's request.
    Request(Pending),
    /// Something else wants the wait to end now ([`Waker::wake`]: a child process exited).
    Wake,
}

/// The listening end, owned by the supervisor's thread.
pub struct Server {
    path: PathBuf,
    token_path: PathBuf,
    rx: mpsc::Receiver<Msg>,
    /// For [`Waker`]s (and so the channel never disconnects while the server lives).
    tx: mpsc::SyncSender<Msg>,
}

/// Ends the supervisor's current (or next) wait in [`Server::next`] early, from any thread:
/// the SIGCHLD watcher's way to have an exited child reaped at once instead of at the next
/// poll.
#[derive(Clone)]
pub struct Waker(mpsc::SyncSender<Msg>);

impl Waker {
    /// Never blocks: with requests queued the wait ends anyway.
    pub fn wake(&self) {
        let _ = self.0.try_send(Msg::Wake);
    }
}

impl Server {
    /// Creates the socket at `path` (its directory `0700`, checked with
    /// [`check_socket_dir`]; the socket `0600`), writes a fresh token to [`token_path`] and
    /// starts the accepting thread. A socket left by a crashed supervisor is replaced; one a
    /// running supervisor answers on is not.
    pub fn bind(path: &Path) -> Result<Self, ControlError> {
        let bind_err = |detail: String| ControlError::Bind {
            path: path.to_path_buf(),
            detail,
        };
        let dir = path
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        if std::fs::symlink_metadata(dir).is_err() {
            std::fs::DirBuilder::new()
                .recursive(true)
                .mode(0o700)
                .create(dir)
                .map_err(|e| bind_err(format!("creating {}: {e}", dir.display())))?;
        }
        check_socket_dir(dir).map_err(bind_err)?;
        if path.exists() {
            if UnixStream::connect(path).is_ok() {
                return Err(bind_err(
                    "another supervisor is answering on it (a pipeline with the same bus prefix \
                     is running)"
                        .into(),
                ));
            }
            std::fs::remove_file(path)
                .map_err(|e| bind_err(format!("removing the stale socket: {e}")))?;
        }
        // The token before the socket: a client that can connect can also read it.
        let token = new_token().map_err(bind_err)?;
        let token_path = token_path(path);
        match std::fs::remove_file(&token_path) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                return Err(bind_err(format!(
                    "removing the old {}: {e}",
                    token_path.display()
                )));
            }
        }
        std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(&token_path)
            .and_then(|mut f| f.write_all(format!("{token}\n").as_bytes()))
            .map_err(|e| bind_err(format!("writing the token {}: {e}", token_path.display())))?;
        // Created 0600 from the start: no window in which others could connect.
        // SAFETY: umask only changes this process's file-creation mask; restored right after.
        let old = unsafe { libc::umask(0o177) };
        let listener = UnixListener::bind(path);
        // SAFETY: as above.
        unsafe { libc::umask(old) };
        let cleanup = |e: ControlError| {
            let _ = std::fs::remove_file(&token_path);
            e
        };
        let listener = listener.map_err(|e| cleanup(bind_err(e.to_string())))?;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))
            .map_err(|e| cleanup(bind_err(format!("setting mode 0600: {e}"))))?;
        let (tx, rx) = mpsc::sync_channel::<Msg>(16);
        let token = Arc::new(token);
        let accept_tx = tx.clone();
        std::thread::Builder::new()
            .name("control".into())
            .spawn(move || accept_loop(listener, accept_tx, token))
            .map_err(|e| cleanup(bind_err(format!("starting the control thread: {e}"))))?;
        tracing::info!(socket = %path.display(), token = %token_path.display(), "control socket ready");
        Ok(Self {
            path: path.to_path_buf(),
            token_path,
            rx,
            tx,
        })
    }

    /// A handle that ends the wait in [`next`](Self::next) early.
    pub fn waker(&self) -> Waker {
        Waker(self.tx.clone())
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The next request, waiting at most `timeout` for one (the supervisor's poll sleep).
    /// `None` also when a [`Waker`] ended the wait.
    pub fn next(&self, timeout: Duration) -> Option<Pending> {
        match self.rx.recv_timeout(timeout) {
            Ok(Msg::Request(p)) => Some(p),
            Ok(Msg::Wake) | Err(_) => None,
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
        let _ = std::fs::remove_file(&self.token_path);
    }
}

fn accept_loop(listener: UnixListener, tx: mpsc::SyncSender<Msg>, token: Arc<String>) {
    for stream in listener.incoming() {
        let Ok(stream) = stream else { continue };
        let tx = tx.clone();
        let token = token.clone();
        // One short-lived thread per connection: a client that never sends its line cannot
        // hold up the next one (an e-stop must get through while a page hangs).
        let _ = std::thread::Builder::new()
            .name("control-conn".into())
            .spawn(move || serve(stream, tx, &token));
    }
}

/// Whether the client closed its end (or the connection broke): a zero-length peek.
fn client_gone(stream: &UnixStream) -> bool {
    let mut b = [0u8; 1];
    // SAFETY: recv(2) into a 1-byte buffer we own, on a socket we own; MSG_PEEK leaves the
    // data in place, MSG_DONTWAIT never blocks.
    let n = unsafe {
        libc::recv(
            stream.as_raw_fd(),
            b.as_mut_ptr().cast(),
            1,
            libc::MSG_PEEK | libc::MSG_DONTWAIT,
        )
    };
    match n {
        0 => true,
        n if n > 0 => false,
        _ => {
            let e = std::io::Error::last_os_error();
            !matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted
            )
        }
    }
}

/// Parses a request line and checks its token. `Err` is the answer to give (nothing is
/// executed).
fn parse_line(line: &str, token: &str) -> Result<Request, Box<Response>> {
    let shown = |s: &str| -> String {
        let s = s.trim_end();
        match s.char_indices().nth(200) {
            Some((i, _)) => format!("{}…", &s[..i]),
            None => s.to_string(),
        }
    };
    let bad = |what: String, e: &dyn std::fmt::Display| {
        Box::new(Response::error(format!(
            "bad request {what:?}: {e} (expected one JSON object per line, e.g. \
             {{\"cmd\":\"status\",\"token\":\"…\"}})"
        )))
    };
    let mut v: serde_json::Value = serde_json::from_str(line).map_err(|e| bad(shown(line), &e))?;
    let Some(obj) = v.as_object_mut() else {
        return Err(bad(shown(line), &"not a JSON object"));
    };
    let given = obj.remove(TOKEN_FIELD);
    let cmd = obj
        .get("cmd")
        .and_then(|c| c.as_str())
        .map(shown)
        .unwrap_or_else(|| "?".into());
    let ok = matches!(&given, Some(serde_json::Value::String(t)) if same_token(t, token));
    if !ok {
        let what = if given.is_none() {
            "without a token"
        } else {
            "with a wrong token"
        };
        tracing::warn!(cmd = %cmd, "control request {what} refused (not executed)");
        return Err(Box::new(Response::error(format!(
            "refused: request {what}; every control request must carry the supervisor's per-run \
             token (the file `<socket>.token`, readable only by the supervisor's user; \
             exo_supervisor::control::Client sends it)"
        ))));
    }
    serde_json::from_value::<Request>(v.clone()).map_err(|e| bad(shown(&v.to_string()), &e))
}

/// Hands `request` to the supervisor and waits for its answer, giving up (and dropping the
/// request, so that it is never executed late) when the client goes away or the supervisor
/// does not take it up within [`ANSWER_TIMEOUT`]. `None`: nobody to answer.
fn forward(stream: &UnixStream, tx: &mpsc::SyncSender<Msg>, request: Request) -> Option<Response> {
    let name = request.name();
    let (pending, reply_rx) = Pending::new(request);
    let state = pending.state.clone();
    if tx.send(Msg::Request(pending)).is_err() {
        return Some(Response::error("the supervisor is stopping"));
    }
    let t0 = Instant::now();
    loop {
        match reply_rx.recv_timeout(CLIENT_CHECK) {
            Ok(r) => return Some(r),
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                return Some(Response::error(
                    "the supervisor dropped the request without an answer (stopping?)",
                ));
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
        }
        let gone = client_gone(stream);
        let late = t0.elapsed() >= ANSWER_TIMEOUT;
        if !(gone || late) {
            continue;
        }
        let gave_up = state
            .compare_exchange(WAITING, GAVE_UP, Ordering::AcqRel, Ordering::Acquire)
            .is_ok();
        if gone {
            if gave_up {
                tracing::info!(
                    cmd = name,
                    "control client went away before its {name} was taken up: dropped"
                );
            }
            return None;
        }
        if gave_up {
            return Some(Response::error(format!(
                "the supervisor did not take up the {name} within {} s (busy starting or stopping \
                 a service?); it was dropped, not executed",
                ANSWER_TIMEOUT.as_secs()
            )));
        }
        // Taken up: being carried out; its answer comes (or the client gives up).
    }
}

fn serve(stream: UnixStream, tx: mpsc::SyncSender<Msg>, token: &str) {
    let _ = stream.set_read_timeout(Some(Duration::from_secs(2)));
    let _ = stream.set_write_timeout(Some(Duration::from_secs(2)));
    let mut line = String::new();
    let read = BufReader::new(&stream)
        .take(MAX_LINE as u64)
        .read_line(&mut line);
    let response = match read {
        Err(e) => Response::error(format!("reading the request: {e}")),
        Ok(0) => return,
        Ok(_) => match parse_line(&line, token) {
            Err(answer) => *answer,
            Ok(request) => match forward(&stream, &tx, request) {
                Some(r) => r,
                None => return,
            },
        },
    };
    let mut out = serde_json::to_string(&response).expect("responses serialise");
    out.push('\n');
    let mut stream = stream;
    let _ = stream.write_all(out.as_bytes());
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A socket path in a directory the server creates (0700) inside a scratch directory of
    /// the test kit (kept while the guard lives).
    fn temp_socket(name: &str) -> (exo_testkit::TempDir, PathBuf) {
        let d = exo_testkit::temp_dir(&format!("control-{name}"));
        let path = d.join("run").join(format!("{name}.sock"));
        (d, path)
    }

    #[test]
    fn requests_roundtrip_as_one_json_line() {
        let r = Request::Swap {
            model: "/m/a.safetensors".into(),
            force: false,
            shadow_frames: Some(50),
        };
        let s = serde_json::to_string(&r).unwrap();
        assert_eq!(
            s,
            r#"{"cmd":"swap","model":"/m/a.safetensors","force":false,"shadow_frames":50}"#
        );
        assert_eq!(serde_json::from_str::<Request>(&s).unwrap(), r);
        assert_eq!(
            serde_json::from_str::<Request>(r#"{"cmd":"estop"}"#).unwrap(),
            Request::Estop
        );
        assert_eq!(
            serde_json::from_str::<Request>(r#"{"cmd":"clear-estop"}"#).unwrap(),
            Request::ClearEstop
        );
        assert!(serde_json::from_str::<Request>(r#"{"cmd":"launch-missiles"}"#).is_err());
    }

    #[test]
    fn a_request_reaches_the_supervisor_thread_and_the_answer_comes_back() {
        let (_dir, path) = temp_socket("roundtrip");
        let server = Server::bind(&path).unwrap();
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600, "socket mode {mode:o}");
        let dir_mode = std::fs::metadata(path.parent().unwrap())
            .unwrap()
            .permissions()
            .mode()
            & 0o777;
        assert_eq!(dir_mode & 0o077, 0, "directory mode {dir_mode:o}");
        let client = Client::new(&path);
        let t = std::thread::spawn(move || client.request(&Request::Estop));
        let pending = server.next(Duration::from_secs(5)).expect("a request");
        assert_eq!(pending.request, Request::Estop);
        pending.reply(Response::ok("stopped"));
        let answer = t.join().unwrap().unwrap();
        assert!(answer.ok);
        assert_eq!(answer.message, "stopped");
        drop(server);
        assert!(!path.exists(), "the socket is removed with the server");
    }

    #[test]
    fn a_waker_ends_the_wait_at_once_and_a_request_still_comes_through() {
        let (_dir, path) = temp_socket("waker");
        let server = Server::bind(&path).unwrap();
        let waker = server.waker();
        let t = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            waker.wake();
        });
        let t0 = Instant::now();
        assert!(server.next(Duration::from_secs(30)).is_none());
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the wake ended a 30 s wait (took {:?})",
            t0.elapsed()
        );
        t.join().unwrap();
        let client = Client::new(&path);
        let t = std::thread::spawn(move || client.request(&Request::Status));
        let pending = server
            .next(Duration::from_secs(5))
            .expect("a request after a wake");
        assert_eq!(pending.request, Request::Status);
        pending.reply(Response::ok("fine"));
        assert!(t.join().unwrap().unwrap().ok);
    }

    #[test]
    fn a_garbage_line_gets_an_error_that_shows_the_expected_form() {
        let (_dir, path) = temp_socket("garbage");
        let _server = Server::bind(&path).unwrap();
        let mut s = UnixStream::connect(&path).unwrap();
        s.write_all(b"hello\n").unwrap();
        let mut answer = String::new();
        BufReader::new(&s).read_line(&mut answer).unwrap();
        let r: Response = serde_json::from_str(&answer).unwrap();
        assert!(!r.ok);
        assert!(r.message.contains("\"hello\""), "{}", r.message);
        assert!(r.message.contains("{\"cmd\":\"status\""), "{}", r.message);
    }

    /// Sends one raw line and reads the answer.
    fn raw(path: &Path, line: &str) -> Response {
        let mut s = UnixStream::connect(path).unwrap();
        s.write_all(line.as_bytes()).unwrap();
        let mut answer = String::new();
        BufReader::new(&s).read_line(&mut answer).unwrap();
        serde_json::from_str(&answer).unwrap()
    }

    #[test]
    fn a_request_without_the_right_token_is_refused_and_never_reaches_the_supervisor() {
        let (_dir, path) = temp_socket("token");
        let server = Server::bind(&path).unwrap();
        let tp = token_path(&path);
        assert_eq!(tp.file_name().unwrap(), "token.sock.token");
        let mode = std::fs::metadata(&tp).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600, "token mode {mode:o}");
        let token = read_token(&path).unwrap();
        assert_eq!(token.len(), TOKEN_HEX_LEN);
        for line in [
            "{\"cmd\":\"clear-estop\"}\n".to_string(),
            "{\"cmd\":\"clear-estop\",\"token\":\"00000000000000000000000000000000\"}\n".into(),
            format!(
                "{{\"cmd\":\"clear-estop\",\"token\":\"{}\"}}\n",
                &token[..31]
            ),
        ] {
            let r = raw(&path, &line);
            assert!(
                !r.ok && r.message.contains("token"),
                "{line}: {}",
                r.message
            );
            assert!(
                !r.message.contains(&token),
                "the answer shows the token: {}",
                r.message
            );
        }
        assert!(
            server.next(Duration::from_millis(200)).is_none(),
            "a refused request reached the supervisor"
        );
        // The right token: it reaches the supervisor (what Client sends).
        let line = request_line(&Request::ClearEstop, &token);
        let t = std::thread::spawn(move || raw(&path, &line));
        let p = server.next(Duration::from_secs(5)).expect("forwarded");
        assert_eq!(p.request, Request::ClearEstop);
        assert!(p.claim());
        p.reply(Response::ok("cleared"));
        assert!(t.join().unwrap().ok);
        // A new supervisor on the same socket has a new token.
        drop(server);
        assert!(!tp.exists(), "the token is removed with the server");
        let (_dir, path) = temp_socket("token");
        let _server = Server::bind(&path).unwrap();
        assert_ne!(read_token(&path).unwrap(), token);
    }

    #[test]
    fn a_socket_directory_others_can_enter_or_a_symlink_is_refused() {
        let base = exo_testkit::temp_dir("control-dir");
        let open = base.join("open");
        std::fs::create_dir(&open).unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o755)).unwrap();
        let e = Server::bind(&open.join("c.sock"))
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("mode 0755") && e.contains("0700"), "{e}");
        assert!(!open.join("c.sock").exists() && !open.join("c.sock.token").exists());
        let private = base.join("private");
        std::fs::create_dir(&private).unwrap();
        std::fs::set_permissions(&private, std::fs::Permissions::from_mode(0o700)).unwrap();
        let link = base.join("link");
        std::os::unix::fs::symlink(&private, &link).unwrap();
        let e = Server::bind(&link.join("c.sock"))
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("symbolic link"), "{e}");
        Server::bind(&private.join("c.sock")).expect("a private directory is fine");
    }

    #[test]
    fn a_request_whose_client_disconnected_is_dropped_not_executed_later() {
        let (_dir, path) = temp_socket("gone");
        let server = Server::bind(&path).unwrap();
        let token = read_token(&path).unwrap();
        let mut s = UnixStream::connect(&path).unwrap();
        s.write_all(request_line(&Request::ClearEstop, &token).as_bytes())
            .unwrap();
        drop(s);
        // The connection's thread notices within a check period.
        std::thread::sleep(CLIENT_CHECK * 6);
        let p = server.next(Duration::from_secs(1)).expect("queued");
        assert!(p.client_gave_up());
        assert!(!p.claim(), "a request whose client went away was taken up");
    }

    #[test]
    fn a_request_not_taken_up_in_time_is_answered_busy_and_dropped() {
        let (_dir, path) = temp_socket("late");
        let server = Server::bind(&path).unwrap();
        let client = Client::new(&path);
        let t0 = std::time::Instant::now();
        let r = client.request(&Request::ClearEstop).unwrap();
        assert!(t0.elapsed() >= ANSWER_TIMEOUT);
        assert!(
            !r.ok && r.message.contains("dropped, not executed"),
            "{}",
            r.message
        );
        let p = server.next(Duration::from_secs(1)).expect("queued");
        assert!(!p.claim(), "a request answered 'busy' was taken up later");
    }

    #[test]
    fn a_second_supervisor_on_the_same_socket_is_refused_and_a_stale_one_replaced() {
        let (_dir, path) = temp_socket("twice");
        let first = Server::bind(&path).unwrap();
        let e = Server::bind(&path).err().expect("refused").to_string();
        assert!(e.contains("another supervisor"), "{e}");
        // A crashed supervisor leaves its socket file behind: nobody answers on it.
        std::mem::forget(first);
        let _ = std::fs::remove_file(&path);
        let stale = UnixListener::bind(&path).unwrap();
        drop(stale);
        assert!(path.exists());
        Server::bind(&path).expect("the stale socket is replaced");
    }

    #[test]
    fn no_supervisor_is_a_clear_error() {
        let e = Client::new("/nonexistent/exo.sock")
            .request(&Request::Status)
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/exo.sock"), "{e}");
        assert!(e.contains("bus prefix"), "{e}");
    }
}
