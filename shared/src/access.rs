//! Access rights: nothing the pipeline creates is readable or writable by other users.
//!
//! Another local user who could write a bus segment could inject assist commands, so every file
//! and shared-memory segment our processes create carries no "other" permission bits
//! (`mode & 0o007 == 0`). Two mechanisms do this:
//!
//! * [`restrict_umask`] adds [`UMASK_OTHERS`] (`0o007`) to the process umask. It is called by
//!   [`crate::logging::init`], which every binary runs first, and the supervisor sets the same
//!   umask in each child before `exec`. Files we create ourselves (logs, summaries, recordings,
//!   datasets, models) are then at most `0o660` and directories `0o770`: the owning user and
//!   group, never everyone. The group bits are kept on purpose, so a group (e.g. `exo`) can read
//!   logs and recordings of a run of another member.
//! * iceoryx2 0.10 sets the modes of its segments and files explicitly with `fchmod`/`chmod`,
//!   so the umask does not reach them. Without its `dev_permissions` feature (which this project
//!   does not enable) they are owner-only (`0o600`, sockets `0o600`, static files `0o400`,
//!   directories `0o750`), with one exception: the node counter segment
//!   `/dev/shm/<prefix><hash>_node.<version>.global_mgmt` is created world-writable (`0o666`,
//!   `enable_global_access(true)` in iceoryx2's `GlobalManagementSegment`).
//!   [`restrict_bus_segments`], called by [`crate::bus::Bus::open`] right after the node is
//!   created, brings it to `0o600` like every other segment of the bus, and refuses a bus whose
//!   segment belongs to another user (another user created the bus first and could write it).
//!
//! The bus itself is therefore owner-only: all processes of a pipeline, observers included, run
//! as the same user. The check used by the tests is [`others_can_access`] / [`check_path`].

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// The bits added to the process umask: no permission at all for "other".
pub const UMASK_OTHERS: u32 = 0o007;
/// The mode given to the bus's world-writable node counter segment.
pub const SEGMENT_MODE: u32 = 0o600;
/// Where Linux keeps POSIX shared memory (`shm_open`).
pub const SHM_DIR: &str = "/dev/shm";

/// A file or segment whose access rights are wrong and could not be fixed.
#[derive(Debug, thiserror::Error)]
pub enum AccessError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "{}: the bus segment belongs to uid {owner}, not to this user (uid {me}): another user created bus prefix {prefix:?} and could write to it; use another prefix or remove the segment",
        path.display()
    )]
    ForeignOwner {
        path: PathBuf,
        prefix: String,
        owner: u32,
        me: u32,
    },
}

/// Adds [`UMASK_OTHERS`] to the process umask (a stricter umask, e.g. `0o077`, stays) and
/// returns the umask in force afterwards. Call it before creating files or threads.
pub fn restrict_umask() -> u32 {
    // SAFETY: umask only swaps the process's file-creation mask.
    unsafe {
        let old = libc::umask(0o077);
        let new = old | UMASK_OTHERS as libc::mode_t;
        libc::umask(new);
        new as u32
    }
}

/// True if a mode gives "other" users any permission (read, write or execute/search).
pub fn others_can_access(mode: u32) -> bool {
    mode & 0o007 != 0
}

/// `Some(mode)` if others can access `path` (the mode bits `0o7777`), `None` if not. A symbolic
/// link is judged by itself, not by what it points to.
pub fn check_path(path: &Path) -> Result<Option<u32>, AccessError> {
    let md = std::fs::symlink_metadata(path).map_err(|source| AccessError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mode = md.permissions().mode() & 0o7777;
    if md.file_type().is_symlink() {
        return Ok(None);
    }
    Ok(others_can_access(mode).then_some(mode))
}

/// True if `name` is the node counter segment of bus `prefix`:
/// `<prefix><40 hex digits>_node.<version>.global_mgmt` (exactly this prefix, not a longer one
/// that starts with it).
pub fn is_global_segment(name: &str, prefix: &str) -> bool {
    let Some(rest) = name.strip_prefix(prefix) else {
        return false;
    };
    let Some(hash) = rest.get(..40) else {
        return false;
    };
    hash.bytes().all(|b| b.is_ascii_hexdigit())
        && rest[40..].starts_with("_node.")
        && rest.ends_with(".global_mgmt")
}

/// Brings the bus's node counter segment in [`SHM_DIR`] to [`SEGMENT_MODE`] (see the module
/// docs); fails if it belongs to another user. Returns the segments it changed.
pub fn restrict_bus_segments(prefix: &str) -> Result<Vec<PathBuf>, AccessError> {
    restrict_segments_in(Path::new(SHM_DIR), prefix)
}

fn restrict_segments_in(dir: &Path, prefix: &str) -> Result<Vec<PathBuf>, AccessError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| AccessError::Io { path, source }
    };
    let mut changed = Vec::new();
    // SAFETY: geteuid cannot fail.
    let me = unsafe { libc::geteuid() };
    for entry in std::fs::read_dir(dir).map_err(io(dir))? {
        let entry = entry.map_err(io(dir))?;
        let name = entry.file_name();
        if !is_global_segment(&name.to_string_lossy(), prefix) {
            continue;
        }
        let path = entry.path();
        let md = match std::fs::symlink_metadata(&path) {
            Ok(md) => md,
            // removed meanwhile (a test cleaning up its prefix)
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
            Err(e) => return Err(io(&path)(e)),
        };
        if md.uid() != me {
            return Err(AccessError::ForeignOwner {
                path,
                prefix: prefix.to_string(),
                owner: md.uid(),
                me,
            });
        }
        if md.permissions().mode() & 0o777 != SEGMENT_MODE {
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(SEGMENT_MODE))
                .map_err(io(&path))?;
            changed.push(path);
        }
    }
    Ok(changed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn others_bits_are_detected() {
        for mode in [0o600, 0o640, 0o660, 0o700, 0o750, 0o770, 0o400, 0o1770] {
            assert!(!others_can_access(mode), "{mode:o}");
        }
        for mode in [0o666, 0o644, 0o604, 0o602, 0o601, 0o755, 0o777, 0o1777] {
            assert!(others_can_access(mode), "{mode:o}");
        }
    }

    fn temp_dir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("exo_access_{tag}_{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn check_path_flags_a_world_readable_file_and_passes_a_private_one() {
        let d = temp_dir("check");
        let open = d.join("open");
        std::fs::write(&open, b"x").unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o644)).unwrap();
        assert_eq!(check_path(&open).unwrap(), Some(0o644));
        let private = d.join("private");
        std::fs::write(&private, b"x").unwrap();
        std::fs::set_permissions(&private, std::fs::Permissions::from_mode(0o660)).unwrap();
        assert_eq!(check_path(&private).unwrap(), None);
        assert!(check_path(&d.join("missing")).is_err());
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn global_segment_names_match_only_their_prefix() {
        let h = "9204dd183d1c4d8e1ff592a30766ffa6765aa8b5";
        assert!(is_global_segment(
            &format!("exo_{h}_node.0_10_0.global_mgmt"),
            "exo_"
        ));
        // a longer prefix that starts with ours is another bus
        assert!(!is_global_segment(
            &format!("exo_test1_{h}_node.0_10_0.global_mgmt"),
            "exo_"
        ));
        assert!(!is_global_segment(
            &format!("exo_{h}_237684795146437049950255719870.data"),
            "exo_"
        ));
        assert!(!is_global_segment(
            &format!("other_{h}_node.0_10_0.global_mgmt"),
            "exo_"
        ));
        assert!(!is_global_segment("exo_short_node.global_mgmt", "exo_"));
    }

    #[test]
    fn world_writable_segment_is_restricted_and_others_left_alone() {
        let d = temp_dir("restrict");
        let h = "9204dd183d1c4d8e1ff592a30766ffa6765aa8b5";
        let seg = d.join(format!("p1_{h}_node.0_10_0.global_mgmt"));
        let other_bus = d.join(format!("p1x_{h}_node.0_10_0.global_mgmt"));
        let data = d.join(format!("p1_{h}_1.data"));
        for p in [&seg, &other_bus, &data] {
            std::fs::write(p, b"0123456789abcdef").unwrap();
            std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o666)).unwrap();
        }
        let changed = restrict_segments_in(&d, "p1_").unwrap();
        assert_eq!(changed, vec![seg.clone()]);
        assert_eq!(check_path(&seg).unwrap(), None);
        assert_eq!(
            std::fs::metadata(&seg).unwrap().permissions().mode() & 0o777,
            SEGMENT_MODE
        );
        // not this bus's counter segment: untouched
        assert_eq!(check_path(&other_bus).unwrap(), Some(0o666));
        assert_eq!(check_path(&data).unwrap(), Some(0o666));
        // a second call changes nothing
        assert!(restrict_segments_in(&d, "p1_").unwrap().is_empty());
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn umask_keeps_others_out_of_new_files() {
        let mask = restrict_umask();
        assert_eq!(mask & UMASK_OTHERS, UMASK_OTHERS);
        let d = temp_dir("umask");
        let f = d.join("new");
        std::fs::write(&f, b"x").unwrap();
        assert_eq!(check_path(&f).unwrap(), None);
        let sub = d.join("sub");
        std::fs::create_dir(&sub).unwrap();
        assert_eq!(check_path(&sub).unwrap(), None);
        std::fs::remove_dir_all(&d).unwrap();
    }
}
