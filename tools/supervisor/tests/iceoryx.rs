//! The dead-node cleanup against real iceoryx2 nodes on a private bus prefix.

mod common;

use std::time::Duration;

use common::{TempDir, esrch, poll_until, unique_prefix};
use exo_supervisor::{
    NodeSweep, Pipeline, Supervisor, SupervisorError, SupervisorEvent, clean_dead_nodes,
};
use iceoryx2::prelude::*;

const HOLD_ENV: &str = "EXO_SUPTEST_HOLD_NODE";
const LIMIT: Duration = Duration::from_secs(60);

/// Not a test by itself: when this test binary is started by the supervisor (with `HOLD_ENV`
/// set) it joins the bus with a publisher, reports ready and waits to be killed.
#[test]
fn helper_hold_node() {
    if std::env::var_os(HOLD_ENV).is_none() {
        return;
    }
    let bus = exo_shared::bus::Bus::open("suptest-holder").expect("joining the bus");
    let _publisher = bus
        .publisher(&exo_shared::topics::FRAMES)
        .expect("publisher");
    println!("holding a node on {}", bus.prefix());
    exo_shared::ready::notify_ready();
    loop {
        std::thread::sleep(Duration::from_secs(1));
    }
}

/// (alive, dead) nodes on a prefix.
fn nodes(prefix: &str) -> (u32, u32) {
    let config = exo_shared::bus::config_for(prefix).unwrap();
    let (mut alive, mut dead) = (0, 0);
    Node::<ipc::Service>::list(&config, |s| {
        match s {
            NodeState::Alive(_) => alive += 1,
            NodeState::Dead(_) => dead += 1,
            _ => {}
        }
        CallbackProgression::Continue
    })
    .unwrap();
    (alive, dead)
}

#[test]
fn cleanup_of_an_empty_bus_is_ok() {
    let sweep = clean_dead_nodes(&unique_prefix()).unwrap();
    assert_eq!(sweep, NodeSweep::default());
}

#[test]
fn cleanup_rejects_a_bad_prefix() {
    assert!(matches!(
        clean_dead_nodes("no spaces allowed"),
        Err(SupervisorError::Bus(_))
    ));
}

#[test]
fn crashed_node_is_cleaned_before_the_restart_and_after_the_stop() {
    let dir = TempDir::new("iox");
    let prefix = unique_prefix();
    let exe = std::env::current_exe().unwrap();
    let text = format!(
        "[bus]\nprefix = \"{prefix}\"\n[supervisor]\nready_timeout_ms = 30000\nstop_grace_ms = 5000\n\
         [[service]]\nname = \"holder\"\ncommand = {exe:?}\n\
         args = [\"--exact\", \"helper_hold_node\", \"--nocapture\", \"--test-threads=1\"]\n\
         env = {{ {HOLD_ENV} = \"1\" }}\nrestart_delay_ms = 10\n",
        exe = exe.display().to_string()
    );
    let path = dir.path().join("pipeline.toml");
    std::fs::write(&path, text).unwrap();
    let mut sup = Supervisor::start(Pipeline::from_file(&path).unwrap()).unwrap();
    let first = sup.service_status("holder").unwrap().pid.unwrap();
    // The holder's node and the supervisor's own (its control plane).
    assert_eq!(nodes(&prefix), (2, 0));

    // A crash: the node cannot clean up after itself.
    // SAFETY: killing our own child.
    assert_eq!(unsafe { libc::kill(first as i32, libc::SIGKILL) }, 0);
    let events = poll_until(&mut sup, LIMIT, |ev| {
        ev.iter()
            .any(|e| matches!(e, SupervisorEvent::Ready { pid, .. } if *pid != first))
    });
    assert!(esrch(first));
    assert!(
        events
            .iter()
            .any(|e| matches!(e, SupervisorEvent::NodesCleaned { removed, .. } if *removed >= 1)),
        "the dead node was not cleaned: {events:#?}"
    );
    assert_eq!(
        nodes(&prefix),
        (2, 0),
        "expected only the new node and the supervisor's"
    );

    // SIGTERM kills the holder without cleanup too; the stop's sweep removes it.
    let report = sup.stop().unwrap();
    assert_eq!(report.stopped.len(), 1);
    assert!(
        matches!(
            report.nodes,
            Ok(NodeSweep {
                removed: 1,
                failed: 0,
                ..
            })
        ),
        "{report:#?}"
    );
    assert_eq!(nodes(&prefix), (0, 0));

    // Leave no trace of the private bus: iceoryx2 keeps a per-prefix management segment.
    let config = exo_shared::bus::config_for(&prefix).unwrap();
    // SAFETY: no process uses this test's unique prefix any more.
    let _ = unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&config) };
}
