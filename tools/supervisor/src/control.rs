//! The supervisor's control socket: swap, rollback, e-stop, restart and status, from `exo-ctl`,
//! the operator console or a test.
//!
//! A Unix stream socket owned by the supervisor, one JSON object per line each way: the client
//! writes a [`Request`] and reads one [`Response`]. The socket lives in a directory only its
//! owner can enter (`0700`) and is itself `0600`, so another local user can neither connect nor
//! replace it (see docs/architecture.md, "Access").
//!
//! Path: `[supervisor] control_socket` of the pipeline file, else [`default_socket_path`] of the
//! bus prefix: `$XDG_RUNTIME_DIR/exo/<prefix>control.sock`, or `/tmp/exo-<uid>/<prefix>control.sock`
//! without `XDG_RUNTIME_DIR`.
//!
//! The server side ([`Server`]) accepts on its own thread and hands each request to the thread
//! that owns the [`crate::Supervisor`] ([`Server::next`]), which answers it between polls; a
//! request that arrives while the supervisor sleeps wakes it at once.
//!
//! ```text
//! → {"cmd":"estop"}
//! ← {"ok":true,"message":"e-stop latched: motors zeroed","status":null}
//! ```

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::fs::{DirBuilderExt, PermissionsExt};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Duration;

use serde::{Deserialize, Serialize};

/// Longest request line the server reads (a model path fits many times over).
pub const MAX_LINE: usize = 64 * 1024;
/// How long the server waits for the supervisor's answer before telling the client it is busy.
pub const ANSWER_TIMEOUT: Duration = Duration::from_secs(5);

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

/// The supervisor's answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Response {
    pub ok: bool,
    /// One line for a human.
    pub message: String,
    /// With `status` (and after every other request, the state it left).
    #[serde(default)]
    pub status: Option<StatusReport>,
}

impl Response {
    pub fn ok(message: impl Into<String>) -> Self {
        Self {
            ok: true,
            message: message.into(),
            status: None,
        }
    }

    pub fn error(message: impl Into<String>) -> Self {
        Self {
            ok: false,
            message: message.into(),
            status: None,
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
}

/// The socket of the pipeline with bus prefix `prefix` when the pipeline file names none.
pub fn default_socket_path(prefix: &str) -> PathBuf {
    runtime_dir().join(format!("{prefix}control.sock"))
}

/// `$XDG_RUNTIME_DIR/exo`, or `/tmp/exo-<uid>`.
pub fn runtime_dir() -> PathBuf {
    match std::env::var_os("XDG_RUNTIME_DIR").filter(|d| !d.is_empty()) {
        Some(d) => PathBuf::from(d).join("exo"),
        // SAFETY: getuid has no preconditions and cannot fail.
        None => PathBuf::from(format!("/tmp/exo-{}", unsafe { libc::getuid() })),
    }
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
        stream.set_read_timeout(Some(self.timeout)).map_err(io)?;
        stream.set_write_timeout(Some(self.timeout)).map_err(io)?;
        let mut line = serde_json::to_string(req).expect("requests serialise");
        line.push('\n');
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

/// A request waiting for the supervisor's answer.
pub struct Pending {
    pub request: Request,
    reply: mpsc::SyncSender<Response>,
}

impl Pending {
    /// Sends the answer back (a client that went away is ignored).
    pub fn reply(self, response: Response) {
        let _ = self.reply.try_send(response);
    }
}

/// The listening end, owned by the supervisor's thread.
pub struct Server {
    path: PathBuf,
    rx: mpsc::Receiver<Pending>,
}

impl Server {
    /// Creates the socket at `path` (its directory `0700`, the socket `0600`) and starts the
    /// accepting thread. A socket left by a crashed supervisor is replaced; one a running
    /// supervisor answers on is not.
    pub fn bind(path: &Path) -> Result<Self, ControlError> {
        let bind_err = |detail: String| ControlError::Bind {
            path: path.to_path_buf(),
            detail,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::DirBuilder::new()
                .recursive(true)
                .mode(0o700)
                .create(dir)
                .map_err(|e| bind_err(format!("creating {}: {e}", dir.display())))?;
        }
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
        // Created 0600 from the start: no window in which others could connect.
        // SAFETY: umask only changes this process's file-creation mask; restored right after.
        let old = unsafe { libc::umask(0o177) };
        let listener = UnixListener::bind(path);
        // SAFETY: as above.
        unsafe { libc::umask(old) };
        let listener = listener.map_err(|e| bind_err(e.to_string()))?;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))
            .map_err(|e| bind_err(format!("setting mode 0600: {e}")))?;
        let (tx, rx) = mpsc::sync_channel::<Pending>(16);
        std::thread::Builder::new()
            .name("control".into())
            .spawn(move || accept_loop(listener, tx))
            .map_err(|e| bind_err(format!("starting the control thread: {e}")))?;
        tracing::info!(socket = %path.display(), "control socket ready");
        Ok(Self {
            path: path.to_path_buf(),
            rx,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The next request, waiting at most `timeout` for one (the supervisor's poll sleep).
    pub fn next(&self, timeout: Duration) -> Option<Pending> {
        self.rx.recv_timeout(timeout).ok()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

fn accept_loop(listener: UnixListener, tx: mpsc::SyncSender<Pending>) {
    for stream in listener.incoming() {
        let Ok(stream) = stream else { continue };
        let tx = tx.clone();
        // One short-lived thread per connection: a client that never sends its line cannot
        // hold up the next one (an e-stop must get through while a page hangs).
        let _ = std::thread::Builder::new()
            .name("control-conn".into())
            .spawn(move || serve(stream, tx));
    }
}

fn serve(stream: UnixStream, tx: mpsc::SyncSender<Pending>) {
    let _ = stream.set_read_timeout(Some(Duration::from_secs(2)));
    let _ = stream.set_write_timeout(Some(Duration::from_secs(2)));
    let mut line = String::new();
    let read = BufReader::new(&stream)
        .take(MAX_LINE as u64)
        .read_line(&mut line);
    let response = match read {
        Err(e) => Response::error(format!("reading the request: {e}")),
        Ok(0) => return,
        Ok(_) => match serde_json::from_str::<Request>(&line) {
            Err(e) => Response::error(format!(
                "bad request {:?}: {e} (expected one JSON object per line, e.g. \
                 {{\"cmd\":\"status\"}})",
                line.trim_end()
            )),
            Ok(request) => {
                let (reply_tx, reply_rx) = mpsc::sync_channel(1);
                match tx.send(Pending {
                    request,
                    reply: reply_tx,
                }) {
                    Err(_) => Response::error("the supervisor is stopping"),
                    Ok(()) => reply_rx.recv_timeout(ANSWER_TIMEOUT).unwrap_or_else(|_| {
                        Response::error(
                            "the supervisor did not answer in time (busy starting a service?)",
                        )
                    }),
                }
            }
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

    fn temp_socket(name: &str) -> PathBuf {
        std::env::temp_dir()
            .join(format!("exo-control-test-{}", std::process::id()))
            .join(format!("{name}.sock"))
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
        let path = temp_socket("roundtrip");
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
    fn a_garbage_line_gets_an_error_that_shows_the_expected_form() {
        let path = temp_socket("garbage");
        let _server = Server::bind(&path).unwrap();
        let mut s = UnixStream::connect(&path).unwrap();
        s.write_all(b"hello\n").unwrap();
        let mut answer = String::new();
        BufReader::new(&s).read_line(&mut answer).unwrap();
        let r: Response = serde_json::from_str(&answer).unwrap();
        assert!(!r.ok);
        assert!(r.message.contains("\"hello\""), "{}", r.message);
        assert!(r.message.contains("{\"cmd\":\"status\"}"), "{}", r.message);
    }

    #[test]
    fn a_second_supervisor_on_the_same_socket_is_refused_and_a_stale_one_replaced() {
        let path = temp_socket("twice");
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
