//! `deploy/check-pi.sh`, the readiness check of a Raspberry Pi, run against a fake machine: a
//! root directory standing in for `/sys` and `/dev` (`EXO_CHECK_ROOT`) and stand-ins for the
//! system commands it asks (`uname`, `getconf`, `systemctl`, `timedatectl`, `bluetoothctl`,
//! `id`, `df`) first in `PATH`, so the outcome does not depend on the host. The binaries are the
//! real ones (linked into a fake `/opt/exo/bin`), so the pipeline check really runs
//! `exo-supervisor --check` on `deploy/pipeline-pi.toml`.
//!
//! * a machine with every problem gets the expected FAIL for each check, NOT READY, exit 1;
//! * a machine with none gets PASS everywhere, READY, exit 0;
//! * on the host itself the script runs to the end without crashing and names every check.

use std::os::unix::fs::{PermissionsExt, symlink};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

fn script() -> PathBuf {
    repo().join("deploy/check-pi.sh")
}

fn write(p: &Path, text: &str) {
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(p, text).unwrap();
}

fn exe(p: &Path, body: &str) {
    write(p, &format!("#!/bin/sh\n{body}\n"));
    std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o755)).unwrap();
}

/// How the fake machine is set up.
struct Machine {
    arch: &'static str,
    long_bit: u32,
    bluetooth: &'static str,
    rfkill_soft: u8,
    groups: &'static str,
    /// Ports of the pipeline that exist (as links to /dev/null).
    ports: &'static [&'static str],
    ntp: &'static str,
    time_wait_sync: &'static str,
    shm_free_kb: u64,
    rtprio: &'static str,
    memlock: &'static str,
    stale_iceoryx2_dir: bool,
}

const PORTS: [&str; 3] = ["exo/board", "exo/tsnd-left", "exo/tsnd-right"];

fn host_arch() -> &'static str {
    std::env::consts::ARCH
}

/// Builds the fake machine in `dir` and runs the check there.
fn run_on(dir: &Path, m: &Machine) -> Output {
    let root = dir.join("root");
    let fake = dir.join("fake-bin");
    // sysfs: one adapter, its rfkill switch; a /dev/shm; the ports that exist
    std::fs::create_dir_all(root.join("sys/class/bluetooth/hci0")).unwrap();
    write(&root.join("sys/class/rfkill/rfkill0/type"), "bluetooth\n");
    write(
        &root.join("sys/class/rfkill/rfkill0/soft"),
        &format!("{}\n", m.rfkill_soft),
    );
    write(&root.join("sys/class/rfkill/rfkill0/hard"), "0\n");
    std::fs::create_dir_all(root.join("dev/shm")).unwrap();
    std::fs::create_dir_all(root.join("dev/exo")).unwrap();
    if m.stale_iceoryx2_dir {
        // left by another user (whoever runs the test is not `exo`)
        std::fs::create_dir_all(root.join("tmp/iceoryx2")).unwrap();
    }
    for p in m.ports {
        symlink("/dev/null", root.join("dev").join(p)).unwrap();
    }
    // the binaries: links to the real ones (exo-supervisor finds its services next to itself)
    let bin = dir.join("opt-exo-bin");
    std::fs::create_dir_all(&bin).unwrap();
    for b in [
        "exo-supervisor",
        "exo-acquire",
        "exo-resample",
        "exo-predict",
        "exo-actuate",
    ] {
        symlink(exo_tests::bin(b), bin.join(b)).unwrap();
    }
    // the system's commands
    exe(&fake.join("uname"), &format!("echo {}", m.arch));
    exe(&fake.join("getconf"), &format!("echo {}", m.long_bit));
    exe(
        &fake.join("dpkg"),
        if m.long_bit == 64 {
            "echo arm64"
        } else {
            "echo armhf"
        },
    );
    exe(
        &fake.join("systemctl"),
        &format!(
            r#"case "$*" in
  "is-active bluetooth.service") echo {bt} ;;
  "is-enabled systemd-time-wait-sync.service") echo {tws} ;;
  "show -p LoadState --value exo-supervisor.service") echo loaded ;;
  "show -p LimitRTPRIO --value exo-supervisor.service") echo {rt} ;;
  "show -p LimitMEMLOCK --value exo-supervisor.service") echo {ml} ;;
  *) echo "fake systemctl: unexpected $*" >&2; exit 1 ;;
esac"#,
            bt = m.bluetooth,
            tws = m.time_wait_sync,
            rt = m.rtprio,
            ml = m.memlock
        ),
    );
    exe(
        &fake.join("timedatectl"),
        &format!(
            r#"[ "$*" = "show -p NTPSynchronized --value" ] && echo {} || exit 1"#,
            m.ntp
        ),
    );
    exe(
        &fake.join("bluetoothctl"),
        r#"[ "$1" = show ] && printf 'Controller B8:27:EB:00:00:01 (public)\n\tPowered: yes\n'"#,
    );
    exe(
        &fake.join("id"),
        &format!(
            r#"case "$*" in
  "-u exo") echo 998 ;;
  "-nG exo") echo "{}" ;;
  "-un") echo someone-else ;;
  *) exit 1 ;;
esac"#,
            m.groups
        ),
    );
    exe(
        &fake.join("df"),
        &format!(
            "echo 'Filesystem 1024-blocks Used Available Capacity Mounted on'\necho 'tmpfs 474000 {} {} 1% /dev/shm'",
            474_000 - m.shm_free_kb,
            m.shm_free_kb
        ),
    );
    let path = format!(
        "{}:{}",
        fake.display(),
        std::env::var("PATH").unwrap_or_else(|_| "/usr/bin:/bin".into())
    );
    Command::new("/bin/sh")
        .arg(script())
        .args(["--pipeline"])
        .arg(repo().join("deploy/pipeline-pi.toml"))
        .arg("--bin")
        .arg(&bin)
        .env("PATH", path)
        .env("EXO_CHECK_ROOT", &root)
        .env("EXO_CHECK_ARCH", host_arch())
        .env_remove("EXO_SHM_NEED_KB")
        .env_remove("EXO_UNIT")
        .output()
        .expect("running check-pi.sh")
}

/// `(status, check, reason)` of every PASS/FAIL line.
fn lines(out: &Output) -> Vec<(String, String, String)> {
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.starts_with("PASS ") || l.starts_with("FAIL "))
        .map(|l| {
            let mut it = l.split_whitespace();
            let status = it.next().unwrap().to_string();
            let check = it.next().unwrap().to_string();
            let rest: Vec<&str> = it.collect();
            (status, check, rest.join(" "))
        })
        .collect()
}

const CHECKS: [&str; 14] = [
    "architecture",
    "userland",
    "binaries",
    "pipeline",
    "user",
    "bluetoothd",
    "adapter",
    "port",
    "clock",
    "time-sync-wait",
    "shm",
    "iceoryx2-dir",
    "rtprio",
    "memlock",
];

fn stdout(out: &Output) -> String {
    format!(
        "{}\n--- stderr\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

#[test]
fn a_pi_with_every_problem_fails_each_check_with_its_reason() {
    let dir = exo_tests::temp_dir("check-pi-bad");
    let out = run_on(
        &dir,
        &Machine {
            arch: "armv7l",
            long_bit: 32,
            bluetooth: "active",
            rfkill_soft: 1,
            groups: "exo dialout",
            ports: &["exo/board"],
            ntp: "no",
            time_wait_sync: "disabled",
            shm_free_kb: 1000,
            rtprio: "0",
            memlock: "8388608",
            stale_iceoryx2_dir: true,
        },
    );
    let text = stdout(&out);
    assert_eq!(out.status.code(), Some(1), "{text}");
    let got = lines(&out);
    let status_of = |check: &str, needle: &str| -> String {
        got.iter()
            .find(|(_, c, r)| c == check && r.contains(needle))
            .map(|(s, _, _)| s.clone())
            .unwrap_or_else(|| panic!("no {check} line with {needle:?}:\n{text}"))
    };
    let expect = [
        ("FAIL", "architecture", "armv7l"),
        ("FAIL", "userland", "LONG_BIT 32"),
        ("FAIL", "binaries", "another machine"),
        ("FAIL", "pipeline", "not checked"),
        ("FAIL", "user", "not in: bluetooth"),
        ("PASS", "bluetoothd", "active"),
        ("FAIL", "adapter", "rfkill0(soft)"),
        (
            "PASS",
            "port",
            "/dev/exo/board: present, read/write for exo",
        ),
        ("FAIL", "port", "/dev/exo/tsnd-left: missing"),
        ("FAIL", "port", "/dev/exo/tsnd-right: missing"),
        ("FAIL", "clock", "NTPSynchronized=no"),
        ("FAIL", "time-sync-wait", "disabled"),
        ("FAIL", "shm", "1000 KiB free"),
        ("FAIL", "iceoryx2-dir", "not exo"),
        (
            "FAIL",
            "rtprio",
            "RLIMIT_RTPRIO 0 (exo-supervisor.service) < 60",
        ),
        ("FAIL", "memlock", "8388608"),
    ];
    for (status, check, needle) in expect {
        assert_eq!(status_of(check, needle), status, "{check}: {text}");
    }
    assert_eq!(got.len(), expect.len(), "{text}");
    assert!(
        text.contains(&format!("NOT READY: 14 of {} checks failed", expect.len())),
        "{text}"
    );
}

#[test]
fn a_ready_pi_passes_every_check() {
    let dir = exo_tests::temp_dir("check-pi-good");
    let out = run_on(
        &dir,
        &Machine {
            arch: host_arch(),
            long_bit: 64,
            bluetooth: "active",
            rfkill_soft: 0,
            groups: "exo dialout bluetooth",
            ports: &PORTS,
            ntp: "yes",
            time_wait_sync: "enabled",
            shm_free_kb: 400_000,
            rtprio: "70",
            memlock: "infinity",
            stale_iceoryx2_dir: false,
        },
    );
    let text = stdout(&out);
    assert_eq!(out.status.code(), Some(0), "{text}");
    let got = lines(&out);
    assert!(got.iter().all(|(s, _, _)| s == "PASS"), "{text}");
    for c in CHECKS {
        assert!(got.iter().any(|(_, g, _)| g == c), "no {c} check:\n{text}");
    }
    // the pipeline check ran the real supervisor on deploy/pipeline-pi.toml
    assert!(
        text.contains("exo-supervisor --check: 4 services resolve"),
        "{text}"
    );
    assert!(text.contains("RLIMIT_RTPRIO 70 (exo-supervisor.service) >= 60"));
    assert_eq!(got.iter().filter(|(_, c, _)| c == "port").count(), 3);
    assert!(text.contains(&format!("READY: all {} checks passed", got.len())));
}

#[test]
fn on_this_machine_it_runs_to_the_end_and_names_every_check() {
    let out = Command::new("/bin/sh")
        .arg(script())
        .args(["--pipeline"])
        .arg(repo().join("deploy/pipeline-pi.toml"))
        .arg("--bin")
        .arg(exo_tests::bin_dir())
        .env_remove("EXO_CHECK_ROOT")
        .output()
        .expect("running check-pi.sh");
    let text = stdout(&out);
    // ready or not (this is rarely a Pi), but never a crash
    assert!(matches!(out.status.code(), Some(0 | 1)), "{text}");
    let got = lines(&out);
    for c in CHECKS {
        if c == "time-sync-wait" && !text.contains("time-sync-wait") {
            continue; // only asked where systemctl exists
        }
        assert!(got.iter().any(|(_, g, _)| g == c), "no {c} check:\n{text}");
    }
    let last = text.lines().rfind(|l| l.contains("READY")).unwrap_or("");
    assert!(
        last.starts_with("READY: ") || last.starts_with("NOT READY: "),
        "{text}"
    );
    assert_eq!(out.status.code() == Some(0), last.starts_with("READY: "));
    // a bad argument is a usage error, not a check result
    let bad = Command::new("/bin/sh")
        .arg(script())
        .arg("--bogus")
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown argument '--bogus'"));
    let help = Command::new("/bin/sh")
        .arg(script())
        .arg("--help")
        .output()
        .unwrap();
    assert!(help.status.success());
    assert!(String::from_utf8_lossy(&help.stdout).contains("--for-service"));
}
