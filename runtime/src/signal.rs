//! Signals to other processes: the one `kill(2)` wrapper of the runtime
//! (the supervisor stopping its children, the policy killing a hung
//! simulator, `fgrl bench faults` killing processes on purpose), and
//! finding a child to send one to.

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

/// The pid of `parent`'s child whose command line holds every one of
/// `words` as a whole argument (Linux: `/proc/PID/task/PID/children`);
/// `None` when there is none, e.g. between a child's death and its restart.
pub fn child_with_args(parent: u32, words: &[&str]) -> Option<u32> {
    let list = std::fs::read_to_string(format!("/proc/{parent}/task/{parent}/children")).ok()?;
    list.split_whitespace().find_map(|pid| {
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
        let args: Vec<String> = cmd
            .split(|&b| b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        words
            .iter()
            .all(|w| args.iter().any(|a| a == w))
            .then(|| pid.parse().ok())
            .flatten()
    })
}
