//! Access rights: while the pipeline runs, and after it stopped, no shared-memory segment,
//! iceoryx2 file or log of its bus is accessible by other users (`mode & 0o007 == 0`), so another
//! local user cannot read the streams or inject assist commands (`exo_shared::access`).
//!
//! The test process keeps the usual umask (`0o022`): only the binaries' own measures keep the
//! "other" bits off.

use std::path::{Path, PathBuf};
use std::time::Duration;

use exo_shared::access::{check_path, others_can_access};
use exo_tests::*;

/// Every path of bus `prefix` (see [`bus_files`]) plus the per-node directories of iceoryx2 that
/// hold them (`/tmp/iceoryx2/nodes/<node id>/`, created by our processes); the shared roots
/// (`/tmp/iceoryx2`, `…/nodes`, `…/services`) are not ours and are left out.
fn owned_paths(prefix: &str) -> Vec<PathBuf> {
    let mut v = bus_files(prefix);
    let nodes = Path::new("/tmp/iceoryx2/nodes");
    let mut dirs: Vec<PathBuf> = v
        .iter()
        .filter_map(|p| p.parent())
        .filter(|d| d.parent() == Some(nodes))
        .map(Path::to_path_buf)
        .collect();
    dirs.sort();
    dirs.dedup();
    v.extend(dirs);
    v
}

/// The paths others can access, with their modes (a path removed meanwhile is skipped).
fn open_to_others(paths: &[PathBuf]) -> Vec<String> {
    paths
        .iter()
        .filter_map(|p| match check_path(p) {
            Ok(Some(mode)) => Some(format!("{:o} {}", mode, p.display())),
            _ => None,
        })
        .collect()
}

fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut v = vec![dir.to_path_buf()];
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                v.extend(files_under(&p));
            } else {
                v.push(p);
            }
        }
    }
    v
}

#[test]
fn the_check_rejects_what_iceoryx2_and_a_default_umask_would_leave() {
    // Without the fix: iceoryx2 makes its node counter segment 0o666, and a log written under
    // the usual umask 0o022 is 0o644; both fail the check. What the fix makes of them passes.
    let dir = temp_dir("access-neg");
    let f = dir.join("f");
    for (mode, open) in [(0o666, true), (0o644, true), (0o600, false), (0o660, false)] {
        std::fs::write(&f, b"x").unwrap();
        std::fs::set_permissions(&f, std::os::unix::fs::PermissionsExt::from_mode(mode)).unwrap();
        assert_eq!(
            open_to_others(std::slice::from_ref(&f)).len(),
            usize::from(open),
            "{mode:o}"
        );
        assert_eq!(others_can_access(mode), open);
    }
}

/// Removes the bus files of a test even when it fails (after its processes are gone); the
/// directory is the [`TempDir`]'s to remove.
struct Cleanup {
    prefix: String,
}

impl Drop for Cleanup {
    fn drop(&mut self) {
        let _ = eventually(Duration::from_secs(10), || {
            processes_on_bus(&self.prefix).is_empty().then_some(())
        });
        remove_bus_files(&self.prefix);
    }
}

#[test]
fn nothing_of_a_running_pipeline_is_accessible_by_others() {
    let prefix = unique_prefix();
    let dir = temp_dir("access");
    // dropped last: after `exo` is killed (if still running)
    let _cleanup = Cleanup {
        prefix: prefix.clone(),
    };
    let out = dir.join("out");
    let mut exo = Proc::spawn(
        "exo",
        &[
            "--duration",
            "6",
            "--quiet",
            "--prefix",
            &prefix,
            "--out",
            out.to_str().unwrap(),
        ],
        &prefix,
        &dir.join("exo.log"),
    );

    // Wait until every kind of bus object exists: payload segments, connections, service
    // files, event sockets, node details and the node counter segment.
    let kinds = [
        ".data",
        ".connection",
        ".dynamic",
        ".service",
        ".event",
        "node.details",
        ".global_mgmt",
    ];
    let running = eventually(Duration::from_secs(20), || {
        let files = owned_paths(&prefix);
        let names: Vec<String> = files.iter().map(|p| p.display().to_string()).collect();
        kinds
            .iter()
            .all(|k| names.iter().any(|n| n.ends_with(k)))
            .then_some(files)
    });
    let running = running.unwrap_or_else(|| {
        panic!(
            "the pipeline did not create every kind of bus file ({kinds:?}); found {:#?}\nexo log:\n{}",
            owned_paths(&prefix),
            read(&dir.join("exo.log"))
        )
    });
    assert!(running.len() >= kinds.len());
    // a second look after the services settled (observers, restarts)
    std::thread::sleep(Duration::from_millis(500));
    let mut all = running;
    all.extend(owned_paths(&prefix));
    let bad = open_to_others(&all);
    assert!(
        bad.is_empty(),
        "accessible by others while running:\n{}",
        bad.join("\n")
    );

    let status = exo
        .wait_timeout(Duration::from_secs(40))
        .expect("exo stops after --duration");
    assert!(
        status.success(),
        "exo failed:\n{}",
        read(&dir.join("exo.log"))
    );

    // What outlives the run: the logs and the summary. No bus file: `exo` removes the node
    // counter segment once the last node of its prefix is gone.
    let left = owned_paths(&prefix);
    assert!(left.is_empty(), "bus files left after the run: {left:#?}");
    let outputs = files_under(&out);
    assert!(
        outputs.iter().any(|p| p.ends_with("summary.json"))
            && outputs
                .iter()
                .any(|p| p.extension().is_some_and(|e| e == "log")),
        "the run wrote its summary and logs: {outputs:#?}"
    );
    let mut after = left;
    after.extend(outputs);
    let bad = open_to_others(&after);
    assert!(
        bad.is_empty(),
        "accessible by others after the run:\n{}",
        bad.join("\n")
    );

    assert!(processes_on_bus(&prefix).is_empty());
}
