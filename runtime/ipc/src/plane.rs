//! The shared-memory data plane of the multi-process runtime (iceoryx2 0.10).
//!
//! * [`RunNode`]: one process's iceoryx2 node inside one run. Every run has
//!   its own iceoryx2 prefix (`fgrl_<run id>_`) *and* its own service names
//!   (`fgrl/<run id>/<channel>`), so two runs on one machine never see each
//!   other, and the dead-node cleanup done at start only touches this run's
//!   leftovers.
//! * [`Sender`] / [`Receiver`]: a publish-subscribe service paired with an
//!   event service of the same name. Publishing alone wakes nobody; a send
//!   publishes one sample and then notifies, a receiver blocks in `poll(2)`
//!   on the event's listener (never spinning).
//! * [`Waiter`]: one `poll` over a process's listeners with a liveness tick;
//!   SIGINT and SIGTERM end a blocked wait with [`IpcError::Stopped`].

use std::fmt::Debug;
use std::os::fd::AsRawFd;
use std::time::{Duration, Instant};

use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use iceoryx2_bb_posix::signal::SignalHandler;

/// The iceoryx2 service flavour: inter-process, shared memory.
pub type Svc = ipc::Service;

/// How long a blocked wait sleeps at most before it checks that its peers are alive.
pub const LIVENESS_TICK: Duration = Duration::from_millis(250);

/// Errors of the data plane.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// The run id cannot name services.
    #[error("run id {0:?}: use 1 to 48 characters of A-Z, a-z, 0-9, `_` and `-`")]
    BadRunId(String),
    /// iceoryx2 refused an operation.
    #[error("iceoryx2: {0}")]
    Iceoryx(String),
    /// A peer sent something this process cannot use.
    #[error("protocol: {0}")]
    Protocol(String),
    /// SIGINT or SIGTERM arrived.
    #[error("stopped by a signal")]
    Stopped,
    /// A peer process went away.
    #[error("peer gone: {0}")]
    PeerGone(String),
    /// A peer did not show up in time.
    #[error("timed out after {secs:.0} s waiting for {what}")]
    Timeout {
        /// What was waited for.
        what: String,
        /// Seconds waited.
        secs: f64,
    },
}

fn ice(what: &str, e: impl Debug) -> IpcError {
    IpcError::Iceoryx(format!("{what}: {e:?}"))
}

/// Checks that a run id can be part of file and service names.
pub fn check_run_id(id: &str) -> Result<(), IpcError> {
    let ok = !id.is_empty()
        && id.len() <= 48
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(IpcError::BadRunId(id.to_string()))
    }
}

/// The iceoryx2 config of a run: the global one with the run's own prefix.
pub fn run_config(run_id: &str) -> Result<Config, IpcError> {
    check_run_id(run_id)?;
    // Quiet: iceoryx2 would note on stderr that it runs without a config file.
    iceoryx2::prelude::set_log_level(LogLevel::Error);
    let mut config = Config::global_config().clone();
    config.global.prefix =
        FileName::new(format!("fgrl_{run_id}_").as_bytes()).map_err(|e| ice("prefix", e))?;
    Ok(config)
}

/// Removes the resources of this run's dead nodes (processes killed before
/// they could clean up); returns how many nodes were removed.
pub fn cleanup_dead_nodes(run_id: &str) -> Result<usize, IpcError> {
    Ok(reap_dead_nodes(&run_config(run_id)?)?.len())
}

/// Removes the resources of the dead nodes of a run config; returns the names
/// of the nodes removed (so a supervisor can tell whom it lost).
pub fn reap_dead_nodes(config: &Config) -> Result<Vec<String>, IpcError> {
    let mut removed = Vec::new();
    Node::<Svc>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            let name = view
                .details()
                .as_ref()
                .map(|d| d.name().to_string())
                .unwrap_or_default();
            if view.try_remove_stale_resources().is_ok() {
                removed.push(name);
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| ice("listing nodes", e))?;
    Ok(removed)
}

/// Removes every leftover file of a run none of whose nodes is alive: what
/// the dead-node cleanup cannot reach, e.g. a service whose creator was killed
/// half-way (iceoryx2 then reports it as "hangs in creation" to the next run
/// of that id). Only names `fgrl_<run id>_` followed by an iceoryx2 hash or
/// id (20+ lowercase hex digits, then `.` or `_`) are touched, so a run whose
/// id extends this one's (`a` and `a_b`) keeps its files. Returns the count.
///
/// Files younger than `min_age` are kept: a process of the run starting at
/// this moment may have just made them (`fgrl launch` passes 2 s before it
/// starts the run's processes, zero after they have all stopped).
pub fn remove_run_files(run_id: &str, min_age: Duration) -> Result<usize, IpcError> {
    if count_nodes(run_id)?.0 > 0 {
        return Ok(0);
    }
    let cutoff = std::time::SystemTime::now() - min_age;
    let stale = |e: &std::fs::DirEntry| {
        e.metadata()
            .and_then(|m| m.modified())
            .is_ok_and(|t| t < cutoff)
    };
    let config = run_config(run_id)?;
    let root = std::path::PathBuf::from(config.global.root_path().to_string());
    let shm = std::path::PathBuf::from("/dev/shm");
    let prefix = format!("fgrl_{run_id}_");
    let ours = |rest: &str| {
        // A node's details file, in the node's own folder.
        if rest == "node.details" {
            return true;
        }
        let n = rest
            .bytes()
            .take_while(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(b))
            .count();
        n >= 20 && matches!(rest.as_bytes().get(n), Some(b'.') | Some(b'_'))
    };
    let mut removed = 0;
    let mut dirs = vec![root, shm.clone()];
    while let Some(d) = dirs.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let Ok(ft) = e.file_type() else { continue };
            if ft.is_dir() {
                if d != shm {
                    dirs.push(e.path());
                }
                continue;
            }
            let name = e.file_name();
            let name = name.to_string_lossy();
            if name.strip_prefix(&prefix).is_some_and(ours)
                && stale(&e)
                && std::fs::remove_file(e.path()).is_ok()
            {
                removed += 1;
                if d != shm {
                    // The folder of a node of this run, now empty (fails otherwise).
                    let _ = std::fs::remove_dir(&d);
                }
            }
        }
    }
    Ok(removed)
}

/// iceoryx2 0.10 creates the global management file of a prefix
/// (`/dev/shm/<prefix><hash>_node.0_10_0.global_mgmt`, 16 bytes) with mode
/// 0666, while every other file of a run is 0600 or 0400: any local user
/// could write it and disturb the run's node bookkeeping. A run's processes
/// are one user's (the other files already keep anybody else out), so the
/// owner tightens it to 0600; a file of another owner is left alone.
fn tighten_global_mgmt(run_id: &str) {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let prefix = format!("fgrl_{run_id}_");
    // SAFETY: geteuid(2) has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    for e in std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
    {
        let name = e.file_name();
        let name = name.to_string_lossy();
        if !(name.starts_with(&prefix) && name.ends_with(".global_mgmt")) {
            continue;
        }
        if let Ok(m) = e.metadata() {
            if m.uid() == me && m.mode() & 0o077 != 0 {
                let _ = std::fs::set_permissions(e.path(), std::fs::Permissions::from_mode(0o600));
            }
        }
    }
}

/// Number of live nodes of a run (for tests and diagnostics).
pub fn count_nodes(run_id: &str) -> Result<(usize, usize), IpcError> {
    let config = run_config(run_id)?;
    let (mut alive, mut dead) = (0, 0);
    Node::<Svc>::list(&config, |state| {
        match state {
            NodeState::Alive(_) => alive += 1,
            NodeState::Dead(_) => dead += 1,
            _ => {}
        }
        CallbackProgression::Continue
    })
    .map_err(|e| ice("listing nodes", e))?;
    Ok((alive, dead))
}

/// The publish-subscribe service of a channel and its paired event service.
type ServicePair<T, H> = (PubSubFactory<Svc, [T], H>, EventFactory<Svc>);

/// One process's node in one run.
pub struct RunNode {
    node: Node<Svc>,
    run_id: String,
    config: Config,
}

/// How many ports of each side a channel has room for.
#[derive(Clone, Copy, Debug)]
pub struct Ports {
    /// Publishers (and notifiers).
    pub senders: usize,
    /// Subscribers (and listeners).
    pub receivers: usize,
    /// Samples a subscriber's buffer holds before the oldest is dropped
    /// (iceoryx2's `subscriber_max_buffer_size`). Every side of a channel
    /// must ask for the same: a later one may open it only with at most
    /// what its creator chose.
    pub depth: usize,
}

impl Ports {
    /// Nodes that may open the service: every port's, plus room for nodes
    /// that died and are not removed yet (at least iceoryx2's default 20).
    pub fn nodes(&self) -> usize {
        crate::protocol::service::max_nodes(self.senders, self.receivers)
    }

    /// One sender, one receiver: every data channel.
    pub const ONE_TO_ONE: Ports = Ports {
        senders: 1,
        receivers: 1,
        depth: crate::protocol::service::SUBSCRIBER_MAX_BUFFER_SIZE,
    };

    /// One sender, one receiver, and a buffer of `depth` samples.
    pub const fn one_to_one_deep(depth: usize) -> Ports {
        Ports {
            depth,
            ..Ports::ONE_TO_ONE
        }
    }
}

/// Element types of payload slices.
pub trait Element: Debug + ZeroCopySend + Copy + Default + 'static {}
impl<T: Debug + ZeroCopySend + Copy + Default + 'static> Element for T {}
/// User-header types.
pub trait Header: Debug + ZeroCopySend + Copy + Default + 'static {}
impl<T: Debug + ZeroCopySend + Copy + Default + 'static> Header for T {}

impl RunNode {
    /// Cleans this run's dead nodes, then creates a node named `name`.
    /// SIGINT/SIGTERM are caught by iceoryx2 and end blocked waits.
    pub fn open(run_id: &str, name: &str) -> Result<Self, IpcError> {
        let config = run_config(run_id)?;
        let removed = cleanup_dead_nodes(run_id)?;
        if removed > 0 {
            tracing::info!(
                event = "leftovers_removed",
                processes = removed,
                "fgrl {name}: removed the leftovers of {removed} dead process(es) of run {run_id}"
            );
        }
        let node = NodeBuilder::new()
            .name(&NodeName::new(name).map_err(|e| ice("node name", e))?)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<Svc>()
            .map_err(|e| ice("creating the node", e))?;
        tighten_global_mgmt(run_id);
        Ok(RunNode {
            node,
            run_id: run_id.to_string(),
            config,
        })
    }

    /// Removes this run's dead nodes; returns their names.
    pub fn reap_dead(&self) -> Result<Vec<String>, IpcError> {
        reap_dead_nodes(&self.config)
    }

    /// The run id.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    fn name(&self, channel: &str) -> Result<ServiceName, IpcError> {
        ServiceName::new(&format!("fgrl/{}/{}", self.run_id, channel))
            .map_err(|e| ice("service name", e))
    }

    fn services<T: Element, H: Header>(
        &self,
        channel: &str,
        ports: Ports,
    ) -> Result<ServicePair<T, H>, IpcError> {
        let name = self.name(channel)?;
        let pubsub = self
            .node
            .service_builder(&name)
            .publish_subscribe::<[T]>()
            .user_header::<H>()
            .max_publishers(ports.senders)
            .max_subscribers(ports.receivers)
            .max_nodes(ports.nodes())
            .history_size(crate::protocol::service::HISTORY_SIZE)
            .subscriber_max_buffer_size(ports.depth.max(1))
            .subscriber_max_borrowed_samples(
                crate::protocol::service::SUBSCRIBER_MAX_BORROWED_SAMPLES,
            )
            .open_or_create()
            .map_err(|e| ice(&format!("service {channel}"), e))?;
        let event = self
            .node
            .service_builder(&name)
            .event()
            .max_notifiers(ports.senders)
            .max_listeners(ports.receivers)
            .max_nodes(ports.nodes())
            .open_or_create()
            .map_err(|e| ice(&format!("event service {channel}"), e))?;
        Ok((pubsub, event))
    }

    /// The sending end of `channel`; `initial_len` sizes the first samples
    /// (larger ones grow the shared memory).
    pub fn sender<T: Element, H: Header>(
        &self,
        channel: &str,
        initial_len: usize,
    ) -> Result<Sender<T, H>, IpcError> {
        self.sender_with(channel, initial_len, Ports::ONE_TO_ONE)
    }

    /// [`RunNode::sender`] on a channel with room for `ports`.
    pub fn sender_with<T: Element, H: Header>(
        &self,
        channel: &str,
        initial_len: usize,
        ports: Ports,
    ) -> Result<Sender<T, H>, IpcError> {
        let (pubsub, event) = self.services::<T, H>(channel, ports)?;
        let publisher = pubsub
            .publisher_builder()
            .initial_max_slice_len(initial_len.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| ice(&format!("publisher {channel}"), e))?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| ice(&format!("notifier {channel}"), e))?;
        Ok(Sender {
            pubsub,
            event,
            publisher,
            notifier,
            channel: channel.to_string(),
        })
    }

    /// The receiving end of `channel`.
    pub fn receiver<T: Element, H: Header>(
        &self,
        channel: &str,
    ) -> Result<Receiver<T, H>, IpcError> {
        self.receiver_with(channel, Ports::ONE_TO_ONE)
    }

    /// [`RunNode::receiver`] on a channel with room for `ports`.
    pub fn receiver_with<T: Element, H: Header>(
        &self,
        channel: &str,
        ports: Ports,
    ) -> Result<Receiver<T, H>, IpcError> {
        let (pubsub, event) = self.services::<T, H>(channel, ports)?;
        let subscriber = pubsub
            .subscriber_builder()
            .create()
            .map_err(|e| ice(&format!("subscriber {channel}"), e))?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| ice(&format!("listener {channel}"), e))?;
        Ok(Receiver {
            pubsub,
            event,
            subscriber,
            listener,
            channel: channel.to_string(),
            seen_publisher: false,
        })
    }

    /// Sleeps up to `d` (returns early on a signal, as [`IpcError::Stopped`]).
    pub fn sleep(&self, d: Duration) -> Result<(), IpcError> {
        self.node.wait(d).map_err(|_| IpcError::Stopped)
    }
}

/// Publisher + notifier of one channel.
pub struct Sender<T: Element, H: Header> {
    pubsub: PubSubFactory<Svc, [T], H>,
    event: EventFactory<Svc>,
    publisher: Publisher<Svc, [T], H>,
    notifier: Notifier<Svc>,
    channel: String,
}

impl<T: Element, H: Header> Sender<T, H> {
    /// The channel name.
    pub fn channel(&self) -> &str {
        &self.channel
    }

    /// True while the receiving end exists.
    pub fn connected(&self) -> bool {
        self.pubsub.dynamic_config().number_of_subscribers() > 0
            && self.event.dynamic_config().number_of_listeners() > 0
    }

    /// Waits (sleeping in 2 ms steps; only at start-up) until the receiving end
    /// exists, so that the first sample is not lost.
    pub fn wait_connected(&self, node: &RunNode, timeout: Duration) -> Result<(), IpcError> {
        let t0 = Instant::now();
        while !self.connected() {
            if t0.elapsed() > timeout {
                return Err(IpcError::Timeout {
                    what: format!("the receiver of {}", self.channel),
                    secs: timeout.as_secs_f64(),
                });
            }
            node.sleep(Duration::from_millis(2))?;
        }
        Ok(())
    }

    /// Loans a sample of `len` elements (zeroed) in shared memory, lets `fill`
    /// write the payload in place and return the header, publishes and notifies.
    pub fn send(&self, len: usize, fill: impl FnOnce(&mut [T]) -> H) -> Result<(), IpcError> {
        let mut sample = self
            .publisher
            .loan_slice(len)
            .map_err(|e| ice(&format!("loan on {}", self.channel), e))?;
        let header = fill(sample.payload_mut());
        *sample.user_header_mut() = header;
        sample
            .send()
            .map_err(|e| ice(&format!("send on {}", self.channel), e))?;
        self.notifier
            .notify()
            .map_err(|e| ice(&format!("notify on {}", self.channel), e))?;
        Ok(())
    }
}

/// Subscriber + listener of one channel.
pub struct Receiver<T: Element, H: Header> {
    pubsub: PubSubFactory<Svc, [T], H>,
    #[allow(dead_code)]
    event: EventFactory<Svc>,
    subscriber: Subscriber<Svc, [T], H>,
    listener: Listener<Svc>,
    channel: String,
    seen_publisher: bool,
}

/// A received sample: header and payload slice, in shared memory.
pub type Received<T, H> = Sample<Svc, [T], H>;

impl<T: Element, H: Header> Receiver<T, H> {
    /// The channel name.
    pub fn channel(&self) -> &str {
        &self.channel
    }

    /// The listener, to attach to a [`Waiter`].
    pub fn listener(&self) -> &Listener<Svc> {
        &self.listener
    }

    /// Takes the next sample, if any (and consumes pending wake-ups).
    pub fn try_receive(&self) -> Result<Option<Received<T, H>>, IpcError> {
        self.listener
            .try_wait(|_| {})
            .map_err(|e| ice(&format!("listener {}", self.channel), e))?;
        self.subscriber
            .receive()
            .map_err(|e| ice(&format!("receive on {}", self.channel), e))
    }

    /// True while a sending end exists.
    pub fn connected(&self) -> bool {
        self.pubsub.dynamic_config().number_of_publishers() > 0
    }

    /// Fails once the sending end, seen before, has gone.
    pub fn check_alive(&mut self) -> Result<(), IpcError> {
        let n = self.pubsub.dynamic_config().number_of_publishers();
        if n > 0 {
            self.seen_publisher = true;
        } else if self.seen_publisher {
            return Err(IpcError::PeerGone(format!(
                "the sender of {} stopped",
                self.channel
            )));
        }
        Ok(())
    }
}

/// Blocks a process on its listeners' file descriptors with one `poll(2)`;
/// [`Waiter::wait`] returns on an event, the liveness tick or a signal.
///
/// Not an iceoryx2 WaitSet: a WaitSet's attachments borrow the listeners,
/// so a loop whose receivers change (a policy lane as simulators join) has to
/// attach them anew for every wait, and each attachment costs iceoryx2 about
/// six syscalls, among them reading `/proc/sys/fs/epoll/max_user_watches`,
/// and a lane and its simulator made three per step. `poll` takes the
/// descriptors as they are, in one syscall. The
/// listeners' events are level-triggered either way (a pending datagram).
pub struct Waiter {
    fds: std::cell::RefCell<Vec<libc::pollfd>>,
}

/// Why [`Waiter::wait`] returned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Wake {
    /// At least one listener has an event.
    Event,
    /// The liveness tick passed without one.
    Tick,
}

impl Waiter {
    /// A new waiter; installs iceoryx2's SIGINT/SIGTERM handler (which only
    /// records the signal) if nothing has yet.
    pub fn new() -> Result<Self, IpcError> {
        // The first query registers the handler; a signal then interrupts
        // `poll` (never restarted, whatever SA_RESTART says) and is seen here.
        SignalHandler::termination_requested();
        Ok(Waiter {
            fds: std::cell::RefCell::new(Vec::new()),
        })
    }

    /// Blocks until one of `listeners` has an event, `tick` passed or a
    /// termination signal arrived ([`IpcError::Stopped`]).
    pub fn wait(&self, listeners: &[&Listener<Svc>], tick: Duration) -> Result<Wake, IpcError> {
        Ok(match self.wait_which(listeners.iter().copied(), tick)? {
            0 => Wake::Tick,
            _ => Wake::Event,
        })
    }

    /// [`Waiter::wait`], telling which listeners have an event: bit `i` of
    /// the result stands for `listeners[i]` (listeners from the 128th on
    /// count as woken whenever any is); 0 when the tick passed. A receiver
    /// whose bit is clear has nothing new (its next sample wakes the next
    /// wait), so a process with many channels only looks at the woken ones.
    pub fn wait_which<'l>(
        &self,
        listeners: impl IntoIterator<Item = &'l Listener<Svc>>,
        tick: Duration,
    ) -> Result<u128, IpcError> {
        self.wait_which_or(listeners, None, tick)
    }

    /// [`Waiter::wait_which`], also woken by `wakeup` (another thread's
    /// [`Wakeup::wake`]): its bit comes after the listeners'. The wakeup is
    /// left set; [`Wakeup::clear`] it before looking at what it announced.
    pub fn wait_which_or<'l>(
        &self,
        listeners: impl IntoIterator<Item = &'l Listener<Svc>>,
        wakeup: Option<&Wakeup>,
        tick: Duration,
    ) -> Result<u128, IpcError> {
        if SignalHandler::termination_requested() {
            return Err(IpcError::Stopped);
        }
        let mut fds = self.fds.borrow_mut();
        fds.clear();
        fds.extend(listeners.into_iter().map(|l| libc::pollfd {
            // SAFETY: the descriptor is only read for this call, while the
            // caller's borrow `'l` keeps its listener, which owns it, open.
            fd: unsafe { l.file_descriptor().native_handle() },
            events: libc::POLLIN,
            revents: 0,
        }));
        fds.extend(wakeup.map(|w| libc::pollfd {
            fd: w.fd.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        }));
        let timeout_ms = tick.as_millis().clamp(1, i32::MAX as u128) as libc::c_int;
        // SAFETY: `fds` is a live, exclusively borrowed array of
        // `fds.len()` pollfd records; poll writes only their `revents`.
        let n = unsafe { libc::poll(fds.as_mut_ptr(), fds.len() as libc::nfds_t, timeout_ms) };
        if n < 0 {
            let e = std::io::Error::last_os_error();
            if e.kind() == std::io::ErrorKind::Interrupted {
                return if SignalHandler::termination_requested() {
                    Err(IpcError::Stopped)
                } else {
                    Ok(0)
                };
            }
            return Err(IpcError::Iceoryx(format!(
                "poll on {} listener(s): {e}",
                fds.len()
            )));
        }
        let mut woke: u128 = 0;
        for (i, f) in fds.iter().enumerate() {
            if f.revents != 0 {
                woke |= if i < 127 { 1 << i } else { u128::MAX << 127 };
            }
        }
        Ok(woke)
    }
}

/// A wakeup another thread of the process can set, for a [`Waiter`] to
/// return on ([`Waiter::wait_which_or`]): how a thread that gets messages
/// from outside iceoryx2 (a zenoh callback) wakes one that waits on
/// iceoryx2 listeners, without that one polling. An `eventfd(2)`: setting
/// it is one `write`, and it stays set until cleared, however often it was
/// set.
#[derive(Debug)]
pub struct Wakeup {
    fd: std::os::fd::OwnedFd,
}

impl Wakeup {
    /// A wakeup that is not set.
    pub fn new() -> Result<Self, IpcError> {
        // SAFETY: eventfd takes no pointers; a non-negative result is a new
        // descriptor that nothing else owns.
        let fd = unsafe { libc::eventfd(0, libc::EFD_CLOEXEC | libc::EFD_NONBLOCK) };
        if fd < 0 {
            return Err(IpcError::Iceoryx(format!(
                "eventfd: {}",
                std::io::Error::last_os_error()
            )));
        }
        // SAFETY: `fd` was just opened above and is owned by nobody else.
        let fd = unsafe { std::os::fd::FromRawFd::from_raw_fd(fd) };
        Ok(Wakeup { fd })
    }

    /// Sets the wakeup (from any thread).
    pub fn wake(&self) {
        let one: u64 = 1;
        // SAFETY: writes the 8 bytes of `one`, which lives across the call,
        // to the descriptor this value owns. It cannot block (EFD_NONBLOCK);
        // the only failure, a counter at its maximum, leaves it set anyway.
        unsafe {
            libc::write(
                self.fd.as_raw_fd(),
                (&one as *const u64).cast(),
                std::mem::size_of::<u64>(),
            )
        };
    }

    /// Clears the wakeup; true when it was set.
    pub fn clear(&self) -> bool {
        let mut n: u64 = 0;
        // SAFETY: reads at most 8 bytes into `n`, which lives across the
        // call, from the descriptor this value owns; non-blocking.
        let r = unsafe {
            libc::read(
                self.fd.as_raw_fd(),
                (&mut n as *mut u64).cast(),
                std::mem::size_of::<u64>(),
            )
        };
        r == std::mem::size_of::<u64>() as isize && n > 0
    }
}

/// True when listener `i` may have an event in a [`Waiter::wait_which`]
/// result; always for listeners from the 128th on, which share one bit.
pub fn woken(bits: u128, i: usize) -> bool {
    i >= 127 || bits & (1 << i) != 0
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    fn no_listeners<'l>() -> std::iter::Empty<&'l Listener<Svc>> {
        std::iter::empty()
    }

    #[test]
    fn a_wakeup_set_by_another_thread_ends_a_wait_until_it_is_cleared() {
        let waiter = Waiter::new().unwrap();
        let wakeup = Arc::new(Wakeup::new().unwrap());
        assert!(!wakeup.clear(), "new wakeups are not set");
        // Not set: the wait runs to its tick.
        let bits = waiter
            .wait_which_or(no_listeners(), Some(&wakeup), Duration::from_millis(20))
            .unwrap();
        assert_eq!(bits, 0);
        let other = wakeup.clone();
        let t = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            other.wake();
            other.wake();
        });
        // Its bit comes after the listeners' (none here: bit 0).
        let bits = waiter
            .wait_which_or(no_listeners(), Some(&wakeup), Duration::from_secs(60))
            .unwrap();
        t.join().unwrap();
        assert!(woken(bits, 0), "{bits:b}");
        // Set twice, cleared once; a wait returns at once until then.
        let again = waiter
            .wait_which_or(no_listeners(), Some(&wakeup), Duration::from_secs(60))
            .unwrap();
        assert!(woken(again, 0));
        assert!(wakeup.clear());
        assert!(!wakeup.clear());
        let bits = waiter
            .wait_which_or(no_listeners(), Some(&wakeup), Duration::from_millis(20))
            .unwrap();
        assert_eq!(bits, 0);
    }
}
