//! What a run starts: the dataset to replay, the pipeline file, the `exo-supervisor` process and
//! the client of its control socket.

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use exo_shared::clock;
use exo_supervisor::Pipeline;
use exo_supervisor::control::{Client, Request, Response, StatusReport};

use crate::Args;

fn toml_str(s: &str) -> String {
    serde_json::to_string(s).expect("strings serialise")
}

fn bin_dir() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating exo-chaos")?;
    Ok(exe.parent().context("exo-chaos has no directory")?.into())
}

pub(crate) fn make_dataset(out: &Path) -> Result<PathBuf> {
    let dir = out.join("data");
    if dir.join("s01").is_dir() {
        return Ok(dir);
    }
    let sim = bin_dir()?.join("exo-sim");
    let st = std::process::Command::new(&sim)
        .args(["--subjects", "1", "--trials", "3", "--out"])
        .arg(&dir)
        .stdout(std::process::Stdio::null())
        .status()
        .with_context(|| format!("running {}", sim.display()))?;
    if !st.success() {
        bail!("{} failed ({st})", sim.display());
    }
    Ok(dir)
}

/// Writes `<out>/pipeline.toml`: the four services, the actuator on the emulated board's pty.
pub(crate) fn write_pipeline(
    args: &Args,
    prefix: &str,
    dataset: &Path,
    out: &Path,
    board: &str,
) -> Result<PathBuf> {
    let service = |name: &str, cmd: &str, extra: &[&str]| {
        let list: Vec<String> = extra.iter().map(|a| toml_str(a)).collect();
        format!(
            "[[service]]\nname = \"{name}\"\ncommand = \"{cmd}\"\nargs = [{}]\nrestart = \
             \"on-failure\"\nrestart_delay_ms = 100\nmax_restart_delay_ms = 400\nmax_restarts = \
             1000\nrestart_window_s = 60\n",
            list.join(", ")
        )
    };
    let dataset = dataset.display().to_string();
    let text = format!(
        "[bus]\nprefix = \"{prefix}\"\n[supervisor]\nlog_dir = {}\nstate_dir = {}\n\
         ready_timeout_ms = 15000\nstop_grace_ms = 2000\n[swap]\nshadow_frames = {}\nstandby = {}\n{}{}{}{}",
        toml_str(&out.join("logs").display().to_string()),
        toml_str(&out.join("state").display().to_string()),
        args.shadow_frames,
        args.standby,
        service("actuate", "exo-actuate", &["--board", board]),
        service("predict", "exo-predict", &["--min-horizon", "12"]),
        service("resample", "exo-resample", &[]),
        service(
            "acquire",
            "exo-acquire",
            &["--source", "replay", "--dataset", &dataset, "--loop"]
        ),
    );
    let path = out.join("pipeline.toml");
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    // A bad file is our error: say so before any process starts.
    Pipeline::from_file(&path).with_context(|| format!("checking {}", path.display()))?;
    Ok(path)
}

/// Starts `exo-supervisor --pipeline FILE` (stdout and stderr appended to `log`), in its own
/// process group (a terminal's Ctrl-C reaches only us; we stop it in order) and with
/// PR_SET_PDEATHSIG so that it does not outlive us.
pub(crate) fn spawn_supervisor(pipeline: &Path, log: &Path) -> Result<Child> {
    let exe = bin_dir()?.join("exo-supervisor");
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    use std::io::Write;
    writeln!(
        f,
        "=== exo-chaos starts exo-supervisor at {:.3} s ===",
        clock::secs(clock::now_ns())
    )?;
    let mut cmd = std::process::Command::new(&exe);
    cmd.arg("--pipeline")
        .arg(pipeline)
        .stdin(std::process::Stdio::null())
        .stdout(f.try_clone()?)
        .stderr(f)
        .process_group(0);
    // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    cmd.spawn()
        .with_context(|| format!("starting {}", exe.display()))
}

/// Whether `pid` is gone (or a zombie: it runs no code any more).
pub(crate) fn dead(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(s) => s
            .rsplit_once(") ")
            .is_some_and(|(_, rest)| rest.starts_with('Z') || rest.starts_with('X')),
    }
}

/// The supervisor as we run it: the child and the client of its control socket.
pub(crate) struct Sup {
    pub(crate) child: Child,
    pub(crate) client: Client,
}

impl Sup {
    pub(crate) fn request(&self, req: &Request) -> Result<Response, String> {
        self.client.request(req).map_err(|e| e.to_string())
    }

    pub(crate) fn status(&self) -> Option<StatusReport> {
        self.request(&Request::Status).ok().and_then(|r| r.status)
    }

    /// SIGTERM, then SIGKILL after `grace`; reaps it.
    pub(crate) fn stop(mut self, grace: Duration) -> Option<std::process::ExitStatus> {
        // SAFETY: a signal to our own child.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let t_end = clock::now_ns() + grace.as_nanos() as u64;
        while clock::now_ns() < t_end {
            if let Ok(Some(st)) = self.child.try_wait() {
                return Some(st);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        eprintln!("exo-chaos: exo-supervisor did not stop within {grace:?}; SIGKILL");
        let _ = self.child.kill();
        self.child.wait().ok()
    }
}
