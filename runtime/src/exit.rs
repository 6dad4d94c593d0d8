//! The exit codes of `fgrl` and its role processes, in one place (the
//! supervisor reads them back from its children).

/// The command did what it was asked.
pub const OK: i32 = 0;
/// An error (printed on stderr).
pub const ERROR: i32 = 1;
/// A role process failed for a reason a restart does not fix (see
/// [`crate::roles::RoleError::is_fatal`]); `fgrl launch` then stops the run
/// instead of starting the process again.
pub const FATAL: i32 = 3;
/// Stopped by SIGINT or SIGTERM (128 + SIGINT, the shell's convention).
pub const INTERRUPTED: i32 = 130;
