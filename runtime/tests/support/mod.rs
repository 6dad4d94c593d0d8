//! Helpers shared by the multi-process tests (a folder, so cargo does not
//! build it as a test of its own).

use std::path::PathBuf;

/// No file of run `run_id` (names starting `fgrl_<run id>_`) is left in
/// shared memory or in iceoryx2's folder once all its processes ended,
/// iceoryx2's global management file of the prefix included. Deliberately a
/// scan of its own, not the launcher's cleanup (`fgrl_ipc::remove_run_files`),
/// which it checks.
pub fn assert_no_leftovers(run_id: &str) {
    let prefix = format!("fgrl_{run_id}_");
    let mut left = Vec::new();
    let mut dirs = vec![PathBuf::from("/dev/shm"), PathBuf::from("/tmp/iceoryx2")];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                dirs.push(e.path());
            } else if e.file_name().to_string_lossy().starts_with(&prefix) {
                left.push(e.path());
            }
        }
    }
    assert!(left.is_empty(), "run {run_id} left behind: {left:?}");
    // (No node left either: a node is files in iceoryx2's folder. Listing
    // the nodes here would itself create the prefix's global management
    // file, the test's own leftover.)
}
