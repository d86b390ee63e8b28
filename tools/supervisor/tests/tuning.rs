//! The real-time knobs: parsing and validation in the pipeline file, and their effect on a
//! started child (read back from `/proc/<pid>/stat` and `/proc/<pid>/status`).

mod common;

use std::time::Duration;

use common::{TempDir, pipeline, wait_for};
use exo_supervisor::{Pipeline, Supervisor, SupervisorEvent, Tuning};

const LIMIT: Duration = Duration::from_secs(30);
const READY: &str = "echo ready $$ >&$EXO_READY_FD";

fn sh(name: &str, script: &str, extra: &str) -> String {
    format!(
        "[[service]]\nname = \"{name}\"\ncommand = \"sh\"\nargs = [\"-c\", '''{script}''']\n{extra}\n"
    )
}

/// (policy, rt_priority) of a process: fields 41 and 40 of `/proc/<pid>/stat`.
fn sched_of(pid: u32) -> (u32, u32) {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // Fields after the command name (which may contain spaces) start at field 3.
    let rest: Vec<&str> = stat
        .rsplit_once(')')
        .unwrap()
        .1
        .split_whitespace()
        .collect();
    let field = |n: usize| rest[n - 3].parse::<u32>().unwrap();
    (field(41), field(40))
}

/// `Cpus_allowed_list` of a process.
fn cpus_of(pid: u32) -> String {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .unwrap()
        .trim()
        .to_string()
}

/// The CPUs this test process may run on.
fn my_cpus() -> Vec<usize> {
    // SAFETY: zeroed cpu_set_t is the empty set; sched_getaffinity fills it.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    assert_eq!(r, 0);
    (0..1024)
        .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
        .collect()
}

#[test]
fn knobs_parse_with_defaults_off() {
    let p = Pipeline::from_str(
        "[[service]]\nname='a'\ncommand='x'\nrealtime_priority = 50\ncpu_affinity = [1, 0]\n\
         lock_memory = true\n[[service]]\nname='b'\ncommand='y'\n",
        "/tmp/p.toml",
    )
    .unwrap();
    assert_eq!(
        p.services[0].tuning,
        Tuning {
            realtime_priority: Some(50),
            cpu_affinity: vec![1, 0],
            lock_memory: true,
        }
    );
    assert!(p.services[1].tuning.is_default());
    p.validate().unwrap();
}

#[test]
fn bad_knobs_name_file_line_and_field() {
    let svc = "[[service]]\nname = 'a'\ncommand = 'x'\n";
    let cases: &[(&str, &str, usize)] = &[
        ("realtime_priority = 0", "service[0].realtime_priority", 4),
        ("realtime_priority = 100", "service[0].realtime_priority", 4),
        ("realtime_priority = -3", "service[0].realtime_priority", 4),
        (
            "realtime_priority = 'high'",
            "service[0].realtime_priority",
            4,
        ),
        ("cpu_affinity = []", "service[0].cpu_affinity", 4),
        ("cpu_affinity = [0, 1024]", "service[0].cpu_affinity[1]", 4),
        ("cpu_affinity = [1, 2, 1]", "service[0].cpu_affinity[2]", 4),
        ("cpu_affinity = 1", "service[0].cpu_affinity", 4),
        ("lock_memory = 'yes'", "service[0].lock_memory", 4),
    ];
    for (line, field, lineno) in cases {
        let text = format!("{svc}{line}\n");
        let e = Pipeline::from_str(&text, "/etc/exo/p.toml").expect_err(line);
        let msg = e.to_string();
        assert_eq!(e.field(), Some(*field), "{line:?} gave {msg}");
        assert_eq!(
            e.location().map(|l| l.line),
            Some(*lineno),
            "{line:?} gave {msg}"
        );
        assert!(msg.starts_with("/etc/exo/p.toml:"), "{msg}");
    }
    // The message says what is expected.
    let e = Pipeline::from_str(&format!("{svc}realtime_priority = 100\n"), "p.toml").unwrap_err();
    assert!(e.to_string().contains("1..=99"), "{e}");
    let e = Pipeline::from_str(&format!("{svc}cpu_affinity = [3, 3]\n"), "p.toml").unwrap_err();
    assert!(e.to_string().contains("listed twice"), "{e}");
    // EXO_LOCK_MEMORY belongs to the supervisor.
    let e = Pipeline::from_str(
        &format!("{svc}env = {{ EXO_LOCK_MEMORY = '1' }}\n"),
        "p.toml",
    )
    .unwrap_err();
    assert_eq!(e.field(), Some("service[0].env.EXO_LOCK_MEMORY"));
}

#[test]
fn validate_checks_knobs_set_in_code() {
    let mut p = Pipeline::from_str("[[service]]\nname='a'\ncommand='x'\n", "p.toml").unwrap();
    p.services[0].tuning.realtime_priority = Some(0);
    assert_eq!(
        p.validate().unwrap_err().field(),
        Some("service[0].realtime_priority")
    );
    p.services[0].tuning.realtime_priority = Some(10);
    p.services[0].tuning.cpu_affinity = vec![0, 0];
    assert_eq!(
        p.validate().unwrap_err().field(),
        Some("service[0].cpu_affinity[1]")
    );
    p.services[0].tuning.cpu_affinity = vec![];
    p.validate().unwrap();
}

#[test]
fn priority_and_affinity_reach_the_child_or_are_reported() {
    let cpu = *my_cpus().first().unwrap();
    let dir = TempDir::new("tuned");
    let p = pipeline(
        &dir,
        "",
        &(sh(
            "tuned",
            &format!("echo lock=$EXO_LOCK_MEMORY; {READY}; exec sleep 60"),
            &format!("realtime_priority = 7\ncpu_affinity = [{cpu}]"),
        ) + &sh(
            "plain",
            &format!("echo lock=${{EXO_LOCK_MEMORY:-unset}}; {READY}; exec sleep 60"),
            "",
        )),
    );
    let mut sup = Supervisor::start(p).unwrap();
    let events = sup.poll().unwrap();
    let st = sup.status();
    let (tuned, plain) = (st[0].pid.unwrap(), st[1].pid.unwrap());
    let refused: Vec<&SupervisorEvent> = events
        .iter()
        .filter(|e| matches!(e, SupervisorEvent::TuningNotApplied { .. }))
        .collect();
    // Affinity to a CPU we run on is always permitted.
    assert_eq!(cpus_of(tuned), cpu.to_string());
    let (policy, prio) = sched_of(tuned);
    if refused.is_empty() {
        assert_eq!((policy, prio), (libc::SCHED_FIFO as u32, 7), "{events:#?}");
    } else {
        // Not permitted here (no CAP_SYS_NICE): started anyway, the warning names service,
        // knob and errno.
        assert_eq!(policy, libc::SCHED_OTHER as u32);
        let msg = refused[0].to_string();
        assert!(
            msg.starts_with("tuned: pid ")
                && msg.contains("realtime_priority = 7")
                && msg.contains("EPERM"),
            "{msg}"
        );
    }
    // The untuned service keeps the normal scheduler and the supervisor's CPUs.
    assert_eq!(sched_of(plain).0, libc::SCHED_OTHER as u32);
    assert_ne!(cpus_of(plain), "", "no CPU list");
    wait_for(LIMIT, "the logs", || {
        dir.read("logs/plain.log").contains("lock=") && dir.read("logs/tuned.log").contains("lock=")
    });
    assert!(dir.read("logs/plain.log").contains("lock=unset\n"));
    assert!(dir.read("logs/tuned.log").contains("lock=\n"));
    sup.stop().unwrap();
}

#[test]
fn a_refused_knob_does_not_stop_the_start() {
    // CPU 1023 exists on no test machine: sched_setaffinity fails with EINVAL.
    let dir = TempDir::new("refused");
    let p = pipeline(
        &dir,
        "",
        &sh(
            "pinned",
            &format!("{READY}; exec sleep 60"),
            "cpu_affinity = [1023]\nlock_memory = true",
        ),
    );
    let mut sup = Supervisor::start(p).unwrap();
    let events = sup.poll().unwrap();
    let pid = sup.status()[0].pid.unwrap();
    let msgs: Vec<String> = events
        .iter()
        .filter(|e| matches!(e, SupervisorEvent::TuningNotApplied { .. }))
        .map(|e| e.to_string())
        .collect();
    assert!(
        msgs.iter().any(|m| m.starts_with(&format!("pinned: pid {pid}: cpu_affinity = [1023] not applied: sched_setaffinity failed with EINVAL"))),
        "{events:#?}"
    );
    // `sh` locks nothing: the supervisor says that lock_memory is not in effect.
    assert!(
        msgs.iter()
            .any(|m| m.contains("lock_memory = true not in effect") && m.contains("VmLck is 0 kB")),
        "{msgs:#?}"
    );
    assert!(
        events.iter().any(|e| matches!(
            e,
            SupervisorEvent::TuningNotApplied {
                knob: "cpu_affinity",
                ..
            }
        )),
        "{events:#?}"
    );
    // The child runs, unpinned, with the memory-lock limit lifted (or, without
    // CAP_SYS_RESOURCE, a warning that it could not be).
    assert_ne!(cpus_of(pid), "1023");
    let limits = std::fs::read_to_string(format!("/proc/{pid}/limits")).unwrap();
    let memlock = limits
        .lines()
        .find(|l| l.starts_with("Max locked memory"))
        .unwrap();
    let refused = msgs.iter().any(|m| {
        m.contains("lock_memory = true not applied: setrlimit(RLIMIT_MEMLOCK) failed with EPERM")
    });
    assert!(
        memlock.contains("unlimited") != refused,
        "{memlock} / {msgs:#?}"
    );
    let log = dir.read("logs/pinned.log");
    assert!(log.contains("=== tuning #1 pid"), "{log}");
    sup.stop().unwrap();
}
