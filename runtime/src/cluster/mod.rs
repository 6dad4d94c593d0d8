//! # Worker hosts joined over zenoh (`fgrl cluster`, `fgrl host`)
//!
//! A run's trainer (`fgrl cluster CONFIG`) listens on a zenoh endpoint
//! (`[cluster] listen`, loopback by default) and spreads each batch of
//! episodes over the worker hosts that joined. A host (`fgrl host
//! --connect ...`) starts its own policy process and simulators, exactly as
//! `fgrl launch` does on one machine (iceoryx2 shared memory inside the
//! host, under a run id of its own), supervises them, and runs the parts of
//! each batch it is sent through its policy like a local trainer would.
//!
//! What crosses the network per generation and host is not the candidates'
//! parameter vectors but the distribution they were drawn from (means,
//! step sizes, diagonals and the random stream before the draws:
//! [`fgrl_trainer::SamplingRecipe`]), a hash the host checks its rebuild
//! against, and the part's set range; returns come back as per-episode,
//! per-level scalars. Full covariance (sampling needs B·D, n² numbers) and
//! an evaluation alone send the parameter sets of the part instead.
//!
//! Modules: [`cli`] (the commands), [`wire`] (messages, keys, admission), [`dispatch`] (who runs
//! what: a state machine without I/O), [`net`] (zenoh sessions),
//! [`trainer`] (the trainer's runner, a thin driver around the
//! dispatcher), [`traffic`] (its per-batch account of the hosts) and
//! [`host`] (the worker host).
//!
//! This module owns the cross-host layer only: it must not change what a
//! batch computes (seeds, job order and results are those of `fgrl train`),
//! and it talks to a host's own processes only through the trainer-policy
//! channels of [`crate::roles::IpcRunner`].

pub mod cli;
pub mod dispatch;
pub mod host;
pub mod net;
pub mod traffic;
pub mod trainer;
pub mod wire;

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::config::RunConfig;

/// The default endpoint: loopback, so nothing is reachable from another
/// machine unless the config says so.
pub(crate) const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

/// The `[cluster]` table of a run config (all optional).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClusterConfig {
    /// Where the trainer listens (a zenoh endpoint: `tcp/ADDR:PORT` or `tls/ADDR:PORT`).
    #[serde(default = "default_listen")]
    pub listen: String,
    /// Where a host connects.
    #[serde(default = "default_listen")]
    pub connect: String,
    /// The run's token (default: `$FGRL_CLUSTER_TOKEN`, else a random one
    /// the trainer keeps in `RUN_DIR/cluster-token`).
    #[serde(default)]
    pub token: Option<String>,
    /// Seconds after which a silent host (or link) counts as lost.
    #[serde(default = "default_timeout")]
    pub host_timeout: f64,
    /// How a host gets a generation's candidates: `auto` (the recipe when
    /// it is smaller than the host's parameter sets), `recipe` or
    /// `explicit` (the figures are the same either way).
    #[serde(default)]
    pub send: SendParams,
    /// How a generation is cut into parts for the hosts: `stream` (small
    /// parts, a few jobs queued at each host) or `rounds` (a round of a
    /// host's slots per part, two held; fewer messages, for episodes as
    /// short as a network round trip). The figures are the same either way.
    #[serde(default)]
    pub parts: PartCut,
    /// TLS: the certificate authority that signed the trainer's (and, for
    /// mutual TLS, the hosts') certificate.
    #[serde(default)]
    pub tls_root_ca: Option<String>,
    /// TLS: this side's certificate (PEM).
    #[serde(default)]
    pub tls_cert: Option<String>,
    /// TLS: this side's private key (PEM).
    #[serde(default)]
    pub tls_key: Option<String>,
    /// Mutual TLS: the trainer admits only hosts whose certificate
    /// `tls_root_ca` signed, and a host presents `tls_cert` (both sides set
    /// it).
    #[serde(default)]
    pub tls_mutual: bool,
}

/// How a host gets a generation's candidates (`[cluster] send`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SendParams {
    /// The sampling recipe when it is smaller than the sets it stands for.
    #[default]
    Auto,
    /// Always the recipe (when the optimiser has one).
    Recipe,
    /// Always the parameter sets.
    Explicit,
}

/// How a generation is cut into parts (`[cluster] parts`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PartCut {
    /// Small parts streamed to each host ([`dispatch::Cut::Stream`]).
    #[default]
    Stream,
    /// A round of the host's slots per part, two held ([`dispatch::Cut::Fill`]).
    Rounds,
}

impl PartCut {
    pub(crate) fn cut(self) -> dispatch::Cut {
        match self {
            PartCut::Stream => dispatch::Cut::Stream,
            PartCut::Rounds => dispatch::Cut::Fill { parts: 2 },
        }
    }
}

fn default_listen() -> String {
    DEFAULT_LISTEN.into()
}
fn default_timeout() -> f64 {
    10.0
}

impl Default for ClusterConfig {
    fn default() -> Self {
        ClusterConfig {
            listen: default_listen(),
            connect: default_listen(),
            token: None,
            host_timeout: default_timeout(),
            send: SendParams::Auto,
            parts: PartCut::Stream,
            tls_root_ca: None,
            tls_cert: None,
            tls_key: None,
            tls_mutual: false,
        }
    }
}

impl ClusterConfig {
    /// The `[cluster]` table of `cfg` (defaults without one).
    pub(crate) fn from_run(cfg: &RunConfig) -> Result<Self, ClusterError> {
        let c: ClusterConfig = match &cfg.cluster {
            None => ClusterConfig::default(),
            Some(t) => t
                .clone()
                .try_into()
                .map_err(|e| ClusterError::Config(format!("[cluster]: {e}")))?,
        };
        if !(c.host_timeout.is_finite() && c.host_timeout >= 0.5) {
            return Err(ClusterError::Config(format!(
                "[cluster] host_timeout = {}: at least 0.5 s",
                c.host_timeout
            )));
        }
        Ok(c)
    }

    /// The TLS settings one side needs, checked before zenoh reads them:
    /// a `tls/` endpoint of the trainer needs its certificate and key, mutual
    /// TLS needs the CA on the trainer and a certificate on a host, and
    /// every named file must exist. `endpoint` is `listen` or `connect`.
    pub(crate) fn check_tls(&self, trainer: bool) -> Result<(), ClusterError> {
        let (key, endpoint) = if trainer {
            ("listen", &self.listen)
        } else {
            ("connect", &self.connect)
        };
        let tls = endpoint.starts_with("tls/");
        let missing = |what: &str, why: &str| {
            Err(ClusterError::Config(format!(
                "[cluster] {what} is needed {why}"
            )))
        };
        if trainer && tls && (self.tls_cert.is_none() || self.tls_key.is_none()) {
            return missing(
                "tls_cert (and tls_key)",
                &format!("to listen on {key} = \"{endpoint}\""),
            );
        }
        if self.tls_mutual {
            if !tls {
                return Err(ClusterError::Config(format!(
                    "[cluster] tls_mutual = true needs a tls/ endpoint, not {key} = \"{endpoint}\""
                )));
            }
            if trainer && self.tls_root_ca.is_none() {
                return missing(
                    "tls_root_ca",
                    "with tls_mutual (the CA of the hosts' certificates)",
                );
            }
            if !trainer && (self.tls_cert.is_none() || self.tls_key.is_none()) {
                return missing("tls_cert (and tls_key)", "on a host with tls_mutual");
            }
        }
        for (name, file) in [
            ("tls_root_ca", &self.tls_root_ca),
            ("tls_cert", &self.tls_cert),
            ("tls_key", &self.tls_key),
        ] {
            if let Some(f) = file {
                if !Path::new(f).is_file() {
                    return Err(ClusterError::Config(format!(
                        "[cluster] {name} = \"{f}\": the file does not exist"
                    )));
                }
            }
        }
        Ok(())
    }
}

/// Errors of the cluster layer.
#[derive(Debug, thiserror::Error)]
pub enum ClusterError {
    /// The `[cluster]` table or a flag is wrong.
    #[error("{0}")]
    Config(String),
    /// zenoh failed.
    #[error("cluster network: {0}")]
    Net(String),
    /// The trainer refused the host; the reason names what differed.
    #[error("the trainer refused this host: {0}")]
    Refused(String),
    /// A peer sent something that does not fit.
    #[error("cluster protocol: {0}")]
    Protocol(String),
    /// No trainer answered.
    #[error("{0}")]
    NoTrainer(String),
    /// A process of the host failed.
    #[error("{0}")]
    Host(String),
    /// The host's policy link failed.
    #[error(transparent)]
    Ipc(#[from] fgrl_ipc::IpcError),
    /// Stopped by a signal.
    #[error("stopped")]
    Stopped,
}
