//! The pipeline file: which services to run, in which order, with which restart policy.
//!
//! ```toml
//! [bus]
//! prefix = "exo_"            # optional; else EXO_BUS_PREFIX, else "exo_"
//! [supervisor]
//! log_dir = "out/logs"       # <log_dir>/<service>.log; default "logs"
//! ready_timeout_ms = 10000
//! stop_grace_ms = 2000
//! [[service]]
//! name = "actuate"
//! command = "exo-actuate"    # bare name: next to the supervisor's executable, then PATH
//! args = ["--board", "emulated"]
//! env = { RUST_LOG = "info" }
//! cwd = "."                  # optional; default: the pipeline file's directory
//! restart = "on-failure"     # never | on-failure | always
//! restart_delay_ms = 200
//! max_restart_delay_ms = 5000
//! max_restarts = 5
//! restart_window_s = 60
//! ready = true
//! realtime_priority = 50     # optional: SCHED_FIFO 1..=99 (see `crate::tuning`)
//! cpu_affinity = [1]         # optional: pin to these CPUs
//! lock_memory = false        # optional: lift RLIMIT_MEMLOCK, ask the service to mlockall
//! wait = "event"             # optional: "spin" busy-polls (give it a pinned core, see deploy-pi.md)
//! [swap]                     # live predictor swap (`exo-ctl swap MODEL`), all optional
//! service = "predict"        # the predictor service; default: the one named "predict"
//! shadow_frames = 200        # frames compared in shadow before the handover
//! gate_mae_n = 50.0          # handover only if the shadow agrees within this MAE (N)
//! handover_margin_frames = 10 # the handover frame is announced this far ahead
//! timeout_ms = 30000         # a swap that has not handed over by then is abandoned
//! trust_wait_ms = 5000       # after the shadow, wait up to this long for the candidate's
//!                            # mounting check to trust the IMUs while the active one's does
//! standby = false            # a hot standby: a second process of the predictor, same model,
//!                            # acted on when the active one misses a frame, promoted at once
//!                            # when it dies (see docs/robustness.md, "Hot standby")
//! standby_cpu_affinity = [0] # optional: the standby's CPUs (default: the service's); the
//!                            # two predictors then never share a core
//! ```
//!
//! `[supervisor] control_socket = "path"` moves the control socket (default:
//! [`crate::control::default_socket_path`] of the bus prefix). `[supervisor] state_dir = "path"`
//! is where the e-stop latch is kept across restarts (default:
//! [`crate::state::default_state_dir`]; `exo-supervisor --state-dir` overrides both).
//!
//! Relative paths (`log_dir`, `cwd`, a `command` containing a `/`) are relative to the file's
//! directory. Services run with that directory (or `cwd`) as their working directory, so
//! relative paths in `args` are relative to it too.
//!
//! Every error names the file, the line and column, and the field (`service[1].restart`; the
//! index counts `[[service]]` tables from 0).

use std::collections::{BTreeMap, HashMap};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;
use toml::Spanned;

use crate::error::{Location, PipelineError};
use crate::tuning::{self, Tuning};

/// Environment variables the supervisor sets itself; a service may not override them.
pub const RESERVED_ENV: &[&str] = &[
    exo_shared::ready::READY_FD_ENV,
    exo_shared::bus::PREFIX_ENV,
    tuning::LOCK_MEMORY_ENV,
];

/// When a service that exited is started again (dora's vocabulary).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    /// Leave it down.
    Never,
    /// Restart after a non-zero exit or a death by signal.
    OnFailure,
    /// Restart after any exit.
    Always,
}

impl RestartPolicy {
    /// Whether an exit (`failed` = non-zero or signal) calls for a restart.
    pub fn restarts_after(self, failed: bool) -> bool {
        match self {
            Self::Never => false,
            Self::OnFailure => failed,
            Self::Always => true,
        }
    }
}

/// One service of the pipeline, resolved and validated.
#[derive(Debug, Clone, PartialEq)]
pub struct ServiceSpec {
    /// Unique name; also the log file's name.
    pub name: String,
    /// The command as written (resolved to a program when the supervisor starts).
    pub command: String,
    pub args: Vec<String>,
    /// Extra environment (on top of the supervisor's own).
    pub env: BTreeMap<String, String>,
    /// Working directory (absolute).
    pub cwd: PathBuf,
    pub restart: RestartPolicy,
    /// First backoff; doubles with each restart up to `max_restart_delay`.
    pub restart_delay: Duration,
    pub max_restart_delay: Duration,
    /// Restarts allowed within `restart_window`; one more failure gives up on the service.
    pub max_restarts: u32,
    pub restart_window: Duration,
    /// Wait for the readiness handshake before starting the next service.
    pub ready: bool,
    /// Real-time knobs applied between fork and exec (`realtime_priority`, `cpu_affinity`,
    /// `lock_memory`).
    pub tuning: Tuning,
}

/// A validated pipeline.
#[derive(Debug, Clone, PartialEq)]
pub struct Pipeline {
    /// Where it came from (for messages).
    pub origin: String,
    /// Directory relative paths were resolved against (absolute).
    pub base_dir: PathBuf,
    /// The bus prefix handed to every child as `EXO_BUS_PREFIX`.
    pub bus_prefix: String,
    /// Directory of the per-service log files (absolute).
    pub log_dir: PathBuf,
    pub ready_timeout: Duration,
    pub stop_grace: Duration,
    /// In start order.
    pub services: Vec<ServiceSpec>,
    /// Where the supervisor answers `exo-ctl` and the console (absolute).
    pub control_socket: PathBuf,
    /// Where the e-stop latch is persisted ([`crate::state`]).
    pub state_dir: PathBuf,
    /// Live predictor swap settings.
    pub swap: SwapSettings,
}

/// The `[swap]` table.
#[derive(Debug, Clone, PartialEq)]
pub struct SwapSettings {
    /// The predictor service (`None`: the pipeline has none to swap).
    pub service: Option<String>,
    pub shadow_frames: u32,
    pub gate_mae_n: f64,
    pub handover_margin_frames: u32,
    pub timeout: Duration,
    /// After the shadow comparison, the handover waits up to this long while the candidate's
    /// mounting check holds its predictions (`flags::UNTRUSTED`) and the active one's does
    /// not (a candidate that joins mid-walk confirms each IMU on the swing first): the old
    /// model keeps assisting meanwhile. Then it hands over anyway (the candidate's assists
    /// stay held until its check trusts the IMUs). Zero: no wait.
    pub trust_wait: Duration,
    /// Run a hot standby of the predictor service.
    pub standby: bool,
    /// CPUs of the standby (empty: the service's `cpu_affinity`). The standby and the active
    /// predictor then never share a core: a new standby takes whichever of the two CPU sets
    /// the active process does not run on (after a promotion, the service's own).
    pub standby_cpu_affinity: Vec<usize>,
}

impl SwapSettings {
    /// The defaults, with the service named "predict" if there is one.
    pub fn defaults_for(services: &[ServiceSpec]) -> Self {
        Self {
            service: services
                .iter()
                .find(|s| s.name == DEFAULT_SWAP_SERVICE)
                .map(|s| s.name.clone()),
            shadow_frames: DEFAULT_SHADOW_FRAMES,
            gate_mae_n: DEFAULT_GATE_MAE_N,
            handover_margin_frames: DEFAULT_HANDOVER_MARGIN,
            timeout: Duration::from_millis(DEFAULT_SWAP_TIMEOUT_MS),
            trust_wait: Duration::from_millis(DEFAULT_TRUST_WAIT_MS),
            standby: false,
            standby_cpu_affinity: Vec::new(),
        }
    }
}

/// The predictor service `[swap]` uses by default.
pub const DEFAULT_SWAP_SERVICE: &str = "predict";
/// Default `shadow_frames` (2 s at 100 Hz).
pub const DEFAULT_SHADOW_FRAMES: u32 = 200;
/// Default `gate_mae_n`.
pub const DEFAULT_GATE_MAE_N: f64 = 50.0;
/// Default `handover_margin_frames`.
pub const DEFAULT_HANDOVER_MARGIN: u32 = 10;
/// Default `timeout_ms`.
pub const DEFAULT_SWAP_TIMEOUT_MS: u64 = 30_000;
/// Default `trust_wait_ms`: a few strides, for a candidate that joined during a pause.
pub const DEFAULT_TRUST_WAIT_MS: u64 = 5_000;

/// Default `[supervisor] log_dir`.
pub const DEFAULT_LOG_DIR: &str = "logs";
/// Default `ready_timeout_ms`.
pub const DEFAULT_READY_TIMEOUT_MS: u64 = 10_000;
/// Default `stop_grace_ms`.
pub const DEFAULT_STOP_GRACE_MS: u64 = 2_000;
/// Default `restart_delay_ms`.
pub const DEFAULT_RESTART_DELAY_MS: u64 = 200;
/// Default `max_restart_delay_ms`.
pub const DEFAULT_MAX_RESTART_DELAY_MS: u64 = 5_000;
/// Default `max_restarts`.
pub const DEFAULT_MAX_RESTARTS: u32 = 5;
/// Default `restart_window_s`.
pub const DEFAULT_RESTART_WINDOW_S: u64 = 60;

const MAX_READY_TIMEOUT_MS: u64 = 3_600_000;
const MAX_STOP_GRACE_MS: u64 = 600_000;
const MAX_DELAY_MS: u64 = 3_600_000;
const MAX_WINDOW_S: u64 = 7 * 86_400;

// ---- raw file schema ---------------------------------------------------------------------

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    bus: Option<RawBus>,
    supervisor: Option<RawSupervisor>,
    swap: Option<RawSwap>,
    #[serde(default)]
    service: Vec<RawService>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBus {
    prefix: Option<Spanned<String>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSupervisor {
    log_dir: Option<Spanned<String>>,
    ready_timeout_ms: Option<Spanned<u64>>,
    stop_grace_ms: Option<Spanned<u64>>,
    control_socket: Option<Spanned<String>>,
    state_dir: Option<Spanned<String>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSwap {
    service: Option<Spanned<String>>,
    shadow_frames: Option<Spanned<u64>>,
    gate_mae_n: Option<Spanned<f64>>,
    handover_margin_frames: Option<Spanned<u64>>,
    timeout_ms: Option<Spanned<u64>>,
    trust_wait_ms: Option<Spanned<u64>>,
    standby: Option<Spanned<bool>>,
    standby_cpu_affinity: Option<Spanned<Vec<Spanned<u64>>>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawService {
    name: Spanned<String>,
    command: Spanned<String>,
    #[serde(default)]
    args: Vec<Spanned<String>>,
    #[serde(default)]
    env: BTreeMap<Spanned<String>, String>,
    cwd: Option<Spanned<String>>,
    restart: Option<RestartPolicy>,
    restart_delay_ms: Option<Spanned<u64>>,
    max_restart_delay_ms: Option<Spanned<u64>>,
    max_restarts: Option<u32>,
    restart_window_s: Option<Spanned<u64>>,
    ready: Option<bool>,
    realtime_priority: Option<Spanned<u64>>,
    cpu_affinity: Option<Spanned<Vec<Spanned<u64>>>>,
    lock_memory: Option<bool>,
    wait: Option<Spanned<String>>,
}

// ---- validation shared by parsing and `Pipeline::validate` --------------------------------

/// Builds `Invalid` errors with the origin and (when parsing) the text for locations.
struct Ctx<'a> {
    origin: &'a str,
    text: Option<&'a str>,
}

impl Ctx<'_> {
    fn invalid(&self, span: Option<Range<usize>>, field: String, message: String) -> PipelineError {
        PipelineError::Invalid {
            origin: self.origin.to_string(),
            location: match (self.text, span) {
                (Some(t), Some(s)) => Some(Location::of_offset(t, s.start)),
                _ => None,
            },
            field,
            message,
        }
    }
}

fn check_name(
    ctx: &Ctx,
    field: String,
    name: &str,
    span: Option<Range<usize>>,
) -> Result<(), PipelineError> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && !name.starts_with('.')
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || b == b'.');
    if ok {
        Ok(())
    } else {
        Err(ctx.invalid(
            span,
            field,
            format!(
                "service name {name:?} must be 1..=64 characters of letters, digits, '_', '-', '.' \
                 (not starting with '.'): it names the log file"
            ),
        ))
    }
}

fn check_text(
    ctx: &Ctx,
    field: String,
    value: &str,
    span: Option<Range<usize>>,
    nonempty: bool,
) -> Result<(), PipelineError> {
    if nonempty && value.trim().is_empty() {
        return Err(ctx.invalid(span, field, "must not be empty".into()));
    }
    if value.contains('\0') {
        return Err(ctx.invalid(span, field, "must not contain a NUL byte".into()));
    }
    Ok(())
}

fn check_range(
    ctx: &Ctx,
    field: String,
    value: u64,
    span: Option<Range<usize>>,
    min: u64,
    max: u64,
    unit: &str,
) -> Result<(), PipelineError> {
    if (min..=max).contains(&value) {
        Ok(())
    } else {
        Err(ctx.invalid(
            span,
            field,
            format!("{value} {unit} is out of range: expected {min}..={max} {unit}"),
        ))
    }
}

fn check_env_key(
    ctx: &Ctx,
    field: String,
    key: &str,
    span: Option<Range<usize>>,
) -> Result<(), PipelineError> {
    if key.is_empty() || key.contains('=') || key.contains('\0') {
        return Err(ctx.invalid(
            span,
            field,
            format!("environment variable name {key:?} must be non-empty without '=' or NUL"),
        ));
    }
    if RESERVED_ENV.contains(&key) {
        return Err(ctx.invalid(
            span,
            field,
            format!("{key} is set by the supervisor itself and cannot be overridden"),
        ));
    }
    Ok(())
}

fn check_prefix(
    ctx: &Ctx,
    field: String,
    prefix: &str,
    span: Option<Range<usize>>,
) -> Result<(), PipelineError> {
    exo_shared::bus::config_for(prefix)
        .map(|_| ())
        .map_err(|e| ctx.invalid(span, field, e.to_string()))
}

/// A value with its span in the file (when parsing).
type AtSpan<T> = (T, Option<Range<usize>>);

/// Checks the knobs: `priority` and the CPUs with their spans (when parsing).
fn check_tuning(
    ctx: &Ctx,
    i: usize,
    priority: Option<AtSpan<u64>>,
    cpus: Option<AtSpan<&[AtSpan<u64>]>>,
) -> Result<(), PipelineError> {
    if let Some((p, span)) = priority
        && !(1..=tuning::MAX_RT_PRIORITY).contains(&p)
    {
        return Err(ctx.invalid(
            span,
            format!("service[{i}].realtime_priority"),
            format!(
                "{p} is out of range: expected a SCHED_FIFO priority 1..={} (leave the field \
                 out for the normal scheduler)",
                tuning::MAX_RT_PRIORITY
            ),
        ));
    }
    if let Some(cpus) = cpus {
        check_cpus(ctx, &format!("service[{i}].cpu_affinity"), cpus)?;
    }
    Ok(())
}

/// A CPU list (`cpu_affinity`, `swap.standby_cpu_affinity`): not empty, each CPU in range and
/// named once.
fn check_cpus(
    ctx: &Ctx,
    field: &str,
    (list, span): AtSpan<&[AtSpan<u64>]>,
) -> Result<(), PipelineError> {
    if list.is_empty() {
        return Err(ctx.invalid(
            span,
            field.to_string(),
            "the CPU list is empty: name at least one CPU, or leave the field out to run on any \
             CPU"
            .into(),
        ));
    }
    for (j, (c, cspan)) in list.iter().enumerate() {
        if *c >= tuning::MAX_CPUS {
            return Err(ctx.invalid(
                cspan.clone(),
                format!("{field}[{j}]"),
                format!(
                    "CPU {c} is out of range: expected 0..={}",
                    tuning::MAX_CPUS - 1
                ),
            ));
        }
        if let Some(k) = list[..j].iter().position(|(d, _)| d == c) {
            return Err(ctx.invalid(
                cspan.clone(),
                format!("{field}[{j}]"),
                format!("CPU {c} is listed twice (also {field}[{k}])"),
            ));
        }
    }
    Ok(())
}

fn resolve(base: &Path, p: &str) -> PathBuf {
    let p = Path::new(p);
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.join(p)
    }
}

/// `[bus]`: the prefix (else `EXO_BUS_PREFIX`, else the default), checked.
fn bus_section(ctx: &Ctx<'_>, raw: Option<RawBus>) -> Result<String, PipelineError> {
    let span = |s: &Spanned<String>| Some(s.span());
    let bus_prefix = match raw.and_then(|b| b.prefix) {
        Some(p) => {
            check_prefix(ctx, "bus.prefix".into(), p.get_ref(), span(&p))?;
            p.into_inner()
        }
        None => {
            let p = exo_shared::bus::prefix_from_env();
            let field = format!("bus.prefix (from {})", exo_shared::bus::PREFIX_ENV);
            check_prefix(ctx, field, &p, None)?;
            p
        }
    };
    Ok(bus_prefix)
}

/// What `[supervisor]` sets, resolved.
struct SupervisorPart {
    control_socket: PathBuf,
    state_dir: PathBuf,
    log_dir: PathBuf,
    ready_timeout_ms: u64,
    stop_grace_ms: u64,
}

/// `[supervisor]`: the control socket, the state and log directories (relative to the file),
/// the readiness timeout and the stop grace.
fn supervisor_section(
    ctx: &Ctx<'_>,
    base_dir: &Path,
    bus_prefix: &str,
    raw: Option<RawSupervisor>,
) -> Result<SupervisorPart, PipelineError> {
    let span = |s: &Spanned<String>| Some(s.span());
    let nspan = |s: &Spanned<u64>| Some(s.span());
    let sup = raw.unwrap_or(RawSupervisor {
        log_dir: None,
        ready_timeout_ms: None,
        stop_grace_ms: None,
        control_socket: None,
        state_dir: None,
    });
    let control_socket = match &sup.control_socket {
        Some(d) => {
            check_text(
                ctx,
                "supervisor.control_socket".into(),
                d.get_ref(),
                span(d),
                true,
            )?;
            resolve(base_dir, d.get_ref())
        }
        None => crate::control::default_socket_path(bus_prefix),
    };
    let state_dir = match &sup.state_dir {
        Some(d) => {
            check_text(
                ctx,
                "supervisor.state_dir".into(),
                d.get_ref(),
                span(d),
                true,
            )?;
            resolve(base_dir, d.get_ref())
        }
        None => crate::state::default_state_dir(),
    };
    let log_dir = match &sup.log_dir {
        Some(d) => {
            check_text(ctx, "supervisor.log_dir".into(), d.get_ref(), span(d), true)?;
            resolve(base_dir, d.get_ref())
        }
        None => base_dir.join(DEFAULT_LOG_DIR),
    };
    let ready_timeout_ms = match &sup.ready_timeout_ms {
        Some(v) => {
            check_range(
                ctx,
                "supervisor.ready_timeout_ms".into(),
                *v.get_ref(),
                nspan(v),
                1,
                MAX_READY_TIMEOUT_MS,
                "ms",
            )?;
            *v.get_ref()
        }
        None => DEFAULT_READY_TIMEOUT_MS,
    };
    let stop_grace_ms = match &sup.stop_grace_ms {
        Some(v) => {
            check_range(
                ctx,
                "supervisor.stop_grace_ms".into(),
                *v.get_ref(),
                nspan(v),
                0,
                MAX_STOP_GRACE_MS,
                "ms",
            )?;
            *v.get_ref()
        }
        None => DEFAULT_STOP_GRACE_MS,
    };
    Ok(SupervisorPart {
        control_socket,
        state_dir,
        log_dir,
        ready_timeout_ms,
        stop_grace_ms,
    })
}

/// One `[[service]]` (the `i`-th): name (unique: `seen` holds the names so far), command,
/// arguments, environment, wait mode, working directory, restart policy and tuning.
fn service_section(
    ctx: &Ctx<'_>,
    base_dir: &Path,
    i: usize,
    s: RawService,
    seen: &mut HashMap<String, usize>,
) -> Result<ServiceSpec, PipelineError> {
    let span = |s: &Spanned<String>| Some(s.span());
    let f = |name: &str| format!("service[{i}].{name}");
    check_name(ctx, f("name"), s.name.get_ref(), span(&s.name))?;
    if let Some(first) = seen.insert(s.name.get_ref().clone(), i) {
        return Err(ctx.invalid(
            span(&s.name),
            f("name"),
            format!(
                "duplicate service name {:?} (also service[{first}])",
                s.name.get_ref()
            ),
        ));
    }
    check_text(
        ctx,
        f("command"),
        s.command.get_ref(),
        span(&s.command),
        true,
    )?;
    for (j, a) in s.args.iter().enumerate() {
        check_text(
            ctx,
            format!("service[{i}].args[{j}]"),
            a.get_ref(),
            span(a),
            false,
        )?;
    }
    let mut env = BTreeMap::new();
    for (k, v) in s.env {
        let field = format!("service[{i}].env.{}", k.get_ref());
        check_env_key(ctx, field.clone(), k.get_ref(), span(&k))?;
        check_text(ctx, field, &v, span(&k), false)?;
        env.insert(k.into_inner(), v);
    }
    // The wait mode reaches the service's runner as EXO_WAIT.
    if let Some(w) = &s.wait {
        if exo_shared::runner::WaitMode::parse(w.get_ref()).is_err() {
            return Err(ctx.invalid(
                span(w),
                f("wait"),
                format!("{:?}: expected \"event\" or \"spin\"", w.get_ref()),
            ));
        }
        env.insert(
            exo_shared::runner::WAIT_ENV.to_string(),
            w.get_ref().clone(),
        );
    }
    let cwd = match &s.cwd {
        Some(c) => {
            check_text(ctx, f("cwd"), c.get_ref(), span(c), true)?;
            resolve(base_dir, c.get_ref())
        }
        None => base_dir.to_path_buf(),
    };
    let get = |v: &Option<Spanned<u64>>, default: u64| v.as_ref().map_or(default, |v| *v.get_ref());
    let delay = get(&s.restart_delay_ms, DEFAULT_RESTART_DELAY_MS);
    let max_delay = get(
        &s.max_restart_delay_ms,
        DEFAULT_MAX_RESTART_DELAY_MS.max(delay),
    );
    let window = get(&s.restart_window_s, DEFAULT_RESTART_WINDOW_S);
    check_range(
        ctx,
        f("restart_delay_ms"),
        delay,
        s.restart_delay_ms.as_ref().map(|v| v.span()),
        1,
        MAX_DELAY_MS,
        "ms",
    )?;
    check_range(
        ctx,
        f("max_restart_delay_ms"),
        max_delay,
        s.max_restart_delay_ms.as_ref().map(|v| v.span()),
        1,
        MAX_DELAY_MS,
        "ms",
    )?;
    if max_delay < delay {
        return Err(ctx.invalid(
            s.max_restart_delay_ms.as_ref().map(|v| v.span()),
            f("max_restart_delay_ms"),
            format!("{max_delay} ms is smaller than restart_delay_ms = {delay} ms"),
        ));
    }
    check_range(
        ctx,
        f("restart_window_s"),
        window,
        s.restart_window_s.as_ref().map(|v| v.span()),
        1,
        MAX_WINDOW_S,
        "s",
    )?;
    let cpus: Option<AtSpan<Vec<AtSpan<u64>>>> = s.cpu_affinity.as_ref().map(|l| {
        (
            l.get_ref()
                .iter()
                .map(|c| (*c.get_ref(), Some(c.span())))
                .collect(),
            Some(l.span()),
        )
    });
    check_tuning(
        ctx,
        i,
        s.realtime_priority
            .as_ref()
            .map(|p| (*p.get_ref(), Some(p.span()))),
        cpus.as_ref().map(|(l, sp)| (l.as_slice(), sp.clone())),
    )?;
    let tuning = Tuning {
        // In 1..=99 (checked above).
        realtime_priority: s.realtime_priority.map(|p| p.into_inner() as u8),
        cpu_affinity: cpus
            .map(|(l, _)| l.into_iter().map(|(c, _)| c as usize).collect())
            .unwrap_or_default(),
        lock_memory: s.lock_memory.unwrap_or(false),
    };
    Ok(ServiceSpec {
        name: s.name.into_inner(),
        command: s.command.into_inner(),
        args: s.args.into_iter().map(Spanned::into_inner).collect(),
        env,
        cwd,
        restart: s.restart.unwrap_or(RestartPolicy::OnFailure),
        restart_delay: ms(delay),
        max_restart_delay: ms(max_delay),
        max_restarts: s.max_restarts.unwrap_or(DEFAULT_MAX_RESTARTS),
        restart_window: Duration::from_secs(window),
        ready: s.ready.unwrap_or(true),
        tuning,
    })
}

/// `[swap]`: the predictor service, the shadow comparison, the handover and the standby.
fn swap_section(
    ctx: &Ctx<'_>,
    raw: Option<RawSwap>,
    services: &[ServiceSpec],
) -> Result<SwapSettings, PipelineError> {
    let span = |s: &Spanned<String>| Some(s.span());
    let nspan = |s: &Spanned<u64>| Some(s.span());
    let mut swap = SwapSettings::defaults_for(services);
    if let Some(w) = raw {
        if let Some(name) = &w.service {
            if !services.iter().any(|s| &s.name == name.get_ref()) {
                return Err(ctx.invalid(
                    span(name),
                    "swap.service".into(),
                    format!(
                        "no service is called {:?} (services: {})",
                        name.get_ref(),
                        services
                            .iter()
                            .map(|s| s.name.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                ));
            }
            swap.service = Some(name.get_ref().clone());
        }
        if let Some(v) = &w.shadow_frames {
            check_range(
                ctx,
                "swap.shadow_frames".into(),
                *v.get_ref(),
                nspan(v),
                1,
                100_000,
                "frames",
            )?;
            swap.shadow_frames = *v.get_ref() as u32;
        }
        if let Some(v) = &w.gate_mae_n {
            let g = *v.get_ref();
            if !(g.is_finite() && g > 0.0) {
                return Err(ctx.invalid(
                    Some(v.span()),
                    "swap.gate_mae_n".into(),
                    format!("{g} is not a positive force in N"),
                ));
            }
            swap.gate_mae_n = g;
        }
        if let Some(v) = &w.handover_margin_frames {
            check_range(
                ctx,
                "swap.handover_margin_frames".into(),
                *v.get_ref(),
                nspan(v),
                2,
                1_000,
                "frames",
            )?;
            swap.handover_margin_frames = *v.get_ref() as u32;
        }
        if let Some(v) = &w.timeout_ms {
            check_range(
                ctx,
                "swap.timeout_ms".into(),
                *v.get_ref(),
                nspan(v),
                100,
                MAX_READY_TIMEOUT_MS,
                "ms",
            )?;
            swap.timeout = ms(*v.get_ref());
        }
        if let Some(v) = &w.trust_wait_ms {
            check_range(
                ctx,
                "swap.trust_wait_ms".into(),
                *v.get_ref(),
                nspan(v),
                0,
                60_000,
                "ms",
            )?;
            swap.trust_wait = ms(*v.get_ref());
        }
        if let Some(v) = &w.standby {
            if *v.get_ref() && swap.service.is_none() {
                return Err(ctx.invalid(
                    Some(v.span()),
                    "swap.standby".into(),
                    "a standby needs a predictor service: name it with swap.service (no \
                     service is called \"predict\")"
                        .into(),
                ));
            }
            swap.standby = *v.get_ref();
        }
        if let Some(l) = &w.standby_cpu_affinity {
            let list: Vec<AtSpan<u64>> = l
                .get_ref()
                .iter()
                .map(|c| (*c.get_ref(), Some(c.span())))
                .collect();
            check_cpus(
                ctx,
                "swap.standby_cpu_affinity",
                (list.as_slice(), Some(l.span())),
            )?;
            if !swap.standby {
                return Err(ctx.invalid(
                    Some(l.span()),
                    "swap.standby_cpu_affinity".into(),
                    "CPUs for a standby that does not run: set swap.standby = true, or leave \
                     the field out"
                        .into(),
                ));
            }
            swap.standby_cpu_affinity = list.iter().map(|(c, _)| *c as usize).collect();
        }
    }
    Ok(swap)
}

fn ms(v: u64) -> Duration {
    Duration::from_millis(v)
}

impl Pipeline {
    /// Reads and validates a pipeline file. Relative paths are relative to its directory.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, PipelineError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|error| PipelineError::Read {
            path: path.to_path_buf(),
            error,
        })?;
        Self::from_str(&text, path)
    }

    /// Parses and validates pipeline text. `origin` names it in errors; its parent directory
    /// (or the current directory when it has none) is the base of relative paths.
    ///
    /// The raw TOML values are read in one pass ([`RawFile`]); each section is then checked
    /// and resolved by its own function, in the file's order: `[bus]`, `[supervisor]`, every
    /// `[[service]]`, `[swap]`.
    pub fn from_str(text: &str, origin: impl AsRef<Path>) -> Result<Self, PipelineError> {
        let origin_path = origin.as_ref();
        let origin = origin_path.display().to_string();
        let raw: RawFile = toml::from_str(text).map_err(|e| syntax_error(&origin, text, e))?;
        let cwd = std::env::current_dir().unwrap_or_else(|_| PathBuf::from("/"));
        let base_dir = match origin_path.parent() {
            Some(p) if !p.as_os_str().is_empty() => cwd.join(p),
            _ => cwd,
        };
        let ctx = Ctx {
            origin: &origin,
            text: Some(text),
        };
        let bus_prefix = bus_section(&ctx, raw.bus)?;
        let sup = supervisor_section(&ctx, &base_dir, &bus_prefix, raw.supervisor)?;
        if raw.service.is_empty() {
            return Err(ctx.invalid(
                None,
                "service".into(),
                "the pipeline has no [[service]] table".into(),
            ));
        }
        let mut seen: HashMap<String, usize> = HashMap::new();
        let mut services = Vec::with_capacity(raw.service.len());
        for (i, s) in raw.service.into_iter().enumerate() {
            services.push(service_section(&ctx, &base_dir, i, s, &mut seen)?);
        }
        let swap = swap_section(&ctx, raw.swap, &services)?;
        Ok(Self {
            origin,
            base_dir,
            bus_prefix,
            log_dir: sup.log_dir,
            ready_timeout: ms(sup.ready_timeout_ms),
            stop_grace: ms(sup.stop_grace_ms),
            services,
            control_socket: sup.control_socket,
            state_dir: sup.state_dir,
            swap,
        })
    }

    /// Checks a pipeline that may have been built or changed in code (the same rules as the
    /// file, without line numbers). [`crate::Supervisor::start`] calls it.
    pub fn validate(&self) -> Result<(), PipelineError> {
        let ctx = Ctx {
            origin: &self.origin,
            text: None,
        };
        check_prefix(&ctx, "bus.prefix".into(), &self.bus_prefix, None)?;
        check_range(
            &ctx,
            "supervisor.ready_timeout_ms".into(),
            dur_ms(self.ready_timeout),
            None,
            1,
            MAX_READY_TIMEOUT_MS,
            "ms",
        )?;
        check_range(
            &ctx,
            "supervisor.stop_grace_ms".into(),
            dur_ms(self.stop_grace),
            None,
            0,
            MAX_STOP_GRACE_MS,
            "ms",
        )?;
        if self.services.is_empty() {
            return Err(ctx.invalid(None, "service".into(), "the pipeline has no service".into()));
        }
        let mut seen: HashMap<&str, usize> = HashMap::new();
        for (i, s) in self.services.iter().enumerate() {
            let f = |name: &str| format!("service[{i}].{name}");
            check_name(&ctx, f("name"), &s.name, None)?;
            if let Some(first) = seen.insert(&s.name, i) {
                return Err(ctx.invalid(
                    None,
                    f("name"),
                    format!(
                        "duplicate service name {:?} (also service[{first}])",
                        s.name
                    ),
                ));
            }
            check_text(&ctx, f("command"), &s.command, None, true)?;
            for (j, a) in s.args.iter().enumerate() {
                check_text(&ctx, format!("service[{i}].args[{j}]"), a, None, false)?;
            }
            for (k, v) in &s.env {
                check_env_key(&ctx, format!("service[{i}].env.{k}"), k, None)?;
                check_text(&ctx, format!("service[{i}].env.{k}"), v, None, false)?;
            }
            let delay = dur_ms(s.restart_delay);
            let max_delay = dur_ms(s.max_restart_delay);
            check_range(
                &ctx,
                f("restart_delay_ms"),
                delay,
                None,
                1,
                MAX_DELAY_MS,
                "ms",
            )?;
            check_range(
                &ctx,
                f("max_restart_delay_ms"),
                max_delay,
                None,
                delay,
                MAX_DELAY_MS,
                "ms",
            )?;
            check_range(
                &ctx,
                f("restart_window_s"),
                s.restart_window.as_secs(),
                None,
                1,
                MAX_WINDOW_S,
                "s",
            )?;
            let cpus: Vec<AtSpan<u64>> = s
                .tuning
                .cpu_affinity
                .iter()
                .map(|&c| (c as u64, None))
                .collect();
            check_tuning(
                &ctx,
                i,
                s.tuning.realtime_priority.map(|p| (u64::from(p), None)),
                // An empty list in code means "no pinning", not an error.
                (!cpus.is_empty()).then_some((cpus.as_slice(), None)),
            )?;
        }
        Ok(())
    }

    /// Moves the pipeline to another bus prefix; a control socket at the old prefix's default
    /// path moves with it.
    pub fn set_bus_prefix(&mut self, prefix: &str) {
        if self.control_socket == crate::control::default_socket_path(&self.bus_prefix) {
            self.control_socket = crate::control::default_socket_path(prefix);
        }
        self.bus_prefix = prefix.to_string();
    }

    /// The service called `name`.
    pub fn service(&self, name: &str) -> Option<&ServiceSpec> {
        self.services.iter().find(|s| s.name == name)
    }

    /// The log file of service `name`: `<log_dir>/<name>.log`.
    pub fn log_path(&self, name: &str) -> PathBuf {
        self.log_dir.join(format!("{name}.log"))
    }
}

fn dur_ms(d: Duration) -> u64 {
    u64::try_from(d.as_millis()).unwrap_or(u64::MAX)
}

/// Turns a toml/serde error into one naming the origin, the line/column and the field.
fn syntax_error(origin: &str, text: &str, e: toml::de::Error) -> PipelineError {
    let span = e.span();
    let message = e.message().trim().to_string();
    // Without the input, toml's Display appends "in `a.b.c`": the key path of the error.
    let mut bare = e.clone();
    bare.set_input(None);
    let bare = bare.to_string();
    let keys = bare
        .lines()
        .rev()
        .find_map(|l| l.strip_prefix("in `").and_then(|r| r.strip_suffix('`')))
        .map(str::to_string);
    // "unknown field `x`" / "missing field `x`": the field is inside the reported table.
    let named = ["unknown field `", "missing field `"].iter().find_map(|p| {
        message
            .strip_prefix(p)
            .and_then(|r| r.split('`').next())
            .map(str::to_string)
    });
    let mut field = match (keys, named) {
        (Some(k), Some(n)) => Some(format!("{k}.{n}")),
        (Some(k), None) => Some(k),
        (None, Some(n)) => Some(n),
        (None, None) => None,
    };
    // Add the array index of the [[service]] table the error is in.
    if let (Some(f), Some(s)) = (&field, &span)
        && (f == "service" || f.starts_with("service."))
        && let Some(index) = service_index_at(text, s.start)
    {
        field = Some(format!("service[{index}]{}", &f["service".len()..]));
    }
    PipelineError::Syntax {
        origin: origin.to_string(),
        location: span.map(|s| Location::of_offset(text, s.start)),
        field,
        message,
    }
}

/// Index of the `[[service]]` table containing byte `offset` (the number of such headers
/// before it, minus one).
fn service_index_at(text: &str, offset: usize) -> Option<usize> {
    let mut end = offset.min(text.len());
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    // A header that starts at or before the offset counts: a span may point at the header.
    let line_end = text[end..].find('\n').map_or(text.len(), |i| end + i);
    let n = text[..line_end]
        .lines()
        .filter(|l| {
            let compact: String = l.chars().filter(|c| !c.is_whitespace()).collect();
            compact.starts_with("[[service]]")
        })
        .count();
    n.checked_sub(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn service_index_counts_headers() {
        let t = "[supervisor]\n[[service]]\nname='a'\n[[ service ]]\nname='b'\n";
        assert_eq!(service_index_at(t, 3), None);
        assert_eq!(service_index_at(t, t.find("'a'").unwrap()), Some(0));
        assert_eq!(service_index_at(t, t.find("'b'").unwrap()), Some(1));
        assert_eq!(service_index_at(t, t.find("[[ service").unwrap()), Some(1));
    }

    #[test]
    fn policy_decisions() {
        assert!(!RestartPolicy::Never.restarts_after(true));
        assert!(RestartPolicy::OnFailure.restarts_after(true));
        assert!(!RestartPolicy::OnFailure.restarts_after(false));
        assert!(RestartPolicy::Always.restarts_after(false));
    }

    #[test]
    fn max_delay_defaults_to_at_least_the_first_delay() {
        let p = Pipeline::from_str(
            "[[service]]\nname='a'\ncommand='x'\nrestart_delay_ms = 9000\n",
            "/tmp/p.toml",
        )
        .unwrap();
        assert_eq!(p.services[0].max_restart_delay, Duration::from_millis(9000));
        assert_eq!(p.base_dir, PathBuf::from("/tmp"));
        assert_eq!(p.log_dir, PathBuf::from("/tmp/logs"));
        p.validate().unwrap();
    }

    #[test]
    fn a_spin_wait_reaches_the_service_and_another_wait_is_refused() {
        let p = Pipeline::from_str(
            "[[service]]\nname='a'\ncommand='x'\nwait = 'spin'\n[[service]]\nname='b'\ncommand='y'\n",
            "/tmp/p.toml",
        )
        .unwrap();
        let env = |i: usize| p.services[i].env.get(exo_shared::runner::WAIT_ENV).cloned();
        assert_eq!(env(0).as_deref(), Some("spin"));
        assert_eq!(env(1), None);
        let e = Pipeline::from_str(
            "[[service]]\nname='a'\ncommand='x'\nwait = 'busy'\n",
            "/tmp/p.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("service[0].wait") && e.contains("\"busy\""),
            "{e}"
        );
    }

    #[test]
    fn a_standby_is_off_by_default_and_needs_a_predictor_service() {
        let svc = "[[service]]\nname='predict'\ncommand='x'\n";
        let p = Pipeline::from_str(svc, "/tmp/p.toml").unwrap();
        assert!(!p.swap.standby);
        let p =
            Pipeline::from_str(&format!("[swap]\nstandby = true\n{svc}"), "/tmp/p.toml").unwrap();
        assert!(p.swap.standby);
        let e = Pipeline::from_str(
            "[swap]\nstandby = true\n[[service]]\nname='a'\ncommand='x'\n",
            "/tmp/p.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("swap.standby") && e.contains("swap.service"),
            "{e}"
        );
    }

    #[test]
    fn the_handovers_wait_for_the_candidates_mounting_check_is_set_and_checked() {
        let svc = "[[service]]\nname='predict'\ncommand='x'\n";
        let parse =
            |swap: &str| Pipeline::from_str(&format!("[swap]\n{swap}\n{svc}"), "/tmp/p.toml");
        assert_eq!(
            parse("").unwrap().swap.trust_wait,
            Duration::from_millis(DEFAULT_TRUST_WAIT_MS)
        );
        assert_eq!(
            parse("trust_wait_ms = 0").unwrap().swap.trust_wait,
            Duration::ZERO
        );
        let e = parse("trust_wait_ms = 60001").unwrap_err().to_string();
        assert!(
            e.contains("swap.trust_wait_ms") && e.contains("p.toml:"),
            "{e}"
        );
    }

    #[test]
    fn the_standbys_cpus_are_checked_like_a_services() {
        let svc = "[[service]]\nname='predict'\ncommand='x'\ncpu_affinity = [2]\n";
        let parse =
            |swap: &str| Pipeline::from_str(&format!("[swap]\n{swap}\n{svc}"), "/tmp/p.toml");
        let p = parse("standby = true").unwrap();
        assert!(p.swap.standby_cpu_affinity.is_empty());
        let p = parse("standby = true\nstandby_cpu_affinity = [0, 3]").unwrap();
        assert_eq!(p.swap.standby_cpu_affinity, vec![0, 3]);
        for (swap, says) in [
            (
                "standby = true\nstandby_cpu_affinity = []",
                "the CPU list is empty",
            ),
            (
                "standby = true\nstandby_cpu_affinity = [1, 1]",
                "listed twice",
            ),
            (
                "standby = true\nstandby_cpu_affinity = [99999]",
                "out of range",
            ),
            ("standby_cpu_affinity = [1]", "a standby that does not run"),
        ] {
            let e = parse(swap).unwrap_err().to_string();
            assert!(
                e.contains("swap.standby_cpu_affinity")
                    && e.contains(says)
                    && e.contains("p.toml:"),
                "{swap}: {e}"
            );
        }
    }
}
