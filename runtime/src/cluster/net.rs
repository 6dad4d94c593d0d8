//! zenoh sessions of the trainer and of a host: who listens, who connects,
//! TLS, and the lease that bounds how long a dead link goes unnoticed.
//! Nothing else in fgrl opens a zenoh session.

use std::time::Duration;

use zenoh::{Config, Session, Wait};

use super::{ClusterConfig, ClusterError};

fn set(c: &mut Config, key: &str, json: &str) -> Result<(), ClusterError> {
    c.insert_json5(key, json)
        .map_err(|e| ClusterError::Net(format!("zenoh config {key} = {json}: {e}")))
}

fn quoted(s: &str) -> String {
    serde_json::to_string(s).expect("a string serialises")
}

/// Peer mode with no multicast scouting and no gossip: a host talks to the
/// trainer it was pointed at and to nobody else, and nothing listens
/// unless told to.
fn base(cfg: &ClusterConfig) -> Result<Config, ClusterError> {
    let mut c = Config::default();
    set(&mut c, "mode", "\"peer\"")?;
    set(&mut c, "scouting/multicast/enabled", "false")?;
    set(&mut c, "scouting/gossip/enabled", "false")?;
    let lease = (cfg.host_timeout * 1000.0).clamp(1000.0, 600_000.0) as u64;
    set(&mut c, "transport/link/tx/lease", &lease.to_string())?;
    if let Some(ca) = &cfg.tls_root_ca {
        set(
            &mut c,
            "transport/link/tls/root_ca_certificate",
            &quoted(ca),
        )?;
    }
    if cfg.tls_mutual {
        set(&mut c, "transport/link/tls/enable_mtls", "true")?;
    }
    Ok(c)
}

/// The trainer's session, listening on `cfg.listen` only.
pub fn trainer_session(cfg: &ClusterConfig) -> Result<Session, ClusterError> {
    cfg.check_tls(true)?;
    let mut c = base(cfg)?;
    set(
        &mut c,
        "listen/endpoints",
        &format!("[{}]", quoted(&cfg.listen)),
    )?;
    set(&mut c, "connect/endpoints", "[]")?;
    if let (Some(cert), Some(key)) = (&cfg.tls_cert, &cfg.tls_key) {
        set(
            &mut c,
            "transport/link/tls/listen_certificate",
            &quoted(cert),
        )?;
        set(
            &mut c,
            "transport/link/tls/listen_private_key",
            &quoted(key),
        )?;
    }
    zenoh::open(c)
        .wait()
        .map_err(|e| ClusterError::Net(format!("listening on {}: {e}", cfg.listen)))
}

/// A host's session, connecting to `cfg.connect` (retried in the
/// background, so a trainer that starts later, or again, is reached).
pub(crate) fn host_session(cfg: &ClusterConfig) -> Result<Session, ClusterError> {
    cfg.check_tls(false)?;
    let mut c = base(cfg)?;
    set(&mut c, "listen/endpoints", "[]")?;
    set(
        &mut c,
        "connect/endpoints",
        &format!("[{}]", quoted(&cfg.connect)),
    )?;
    // No timeout (-1) and no exit on failure: the session opens at once and
    // connects in the background, retrying; zenoh also reconnects to a
    // configured endpoint whose link closed (a trainer killed and started
    // again). A timeout of 0 would try once and never again.
    set(&mut c, "connect/timeout_ms", "-1")?;
    set(&mut c, "connect/exit_on_failure", "false")?;
    set(
        &mut c,
        "connect/retry",
        "{period_init_ms: 200, period_max_ms: 2000, period_increase_factor: 2}",
    )?;
    if let (Some(cert), Some(key)) = (&cfg.tls_cert, &cfg.tls_key) {
        // Presented to a trainer that asks for it (`tls_mutual`).
        set(
            &mut c,
            "transport/link/tls/connect_certificate",
            &quoted(cert),
        )?;
        set(
            &mut c,
            "transport/link/tls/connect_private_key",
            &quoted(key),
        )?;
    }
    zenoh::open(c)
        .wait()
        .map_err(|e| ClusterError::Net(format!("connecting to {}: {e}", cfg.connect)))
}

/// How long a host waits for the trainer's answer to one join request.
pub(crate) const JOIN_QUERY_TIMEOUT: Duration = Duration::from_secs(3);
