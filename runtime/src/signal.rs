//! Signals to other processes: the one `kill(2)` wrapper of the runtime
//! (the supervisor stopping its children, the policy killing a hung
//! simulator, `fgrl bench faults` killing processes on purpose).

/// Sends `signal` (e.g. `libc::SIGKILL`) to process `pid`.
///
/// Callers pass a pid they know to be a process of this run (a child they
/// spawned, or a simulator that declared its own pid); pid 0 is refused,
/// since `kill(0, …)` would signal the caller's whole process group.
pub fn kill(pid: u32, signal: libc::c_int) -> std::io::Result<()> {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return Err(std::io::Error::from(std::io::ErrorKind::InvalidInput));
    };
    if pid == 0 {
        return Err(std::io::Error::from(std::io::ErrorKind::InvalidInput));
    }
    // SAFETY: kill(2) takes plain integers and touches no memory of ours;
    // pid > 0 names one process (never a group).
    if unsafe { libc::kill(pid, signal) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}
