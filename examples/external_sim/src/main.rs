//! `fgrl-external-sim`: a simulator outside fgrl that joins a running fgrl
//! run (`[env] kind = "external"`) and hosts its own environment, the 2-D
//! rendezvous task of [`rendezvous`], in `--slots` environment slots.
//!
//! It implements [`fgrl_sim::Env`] and leaves the protocol (join handshake,
//! sessions, rejoining a restarted policy) to
//! [`fgrl_ipc::client::serve`]; `docs/protocol.md` describes the same
//! exchange for simulators written in other languages.
//!
//! Exit codes: 0 the run is over (or `--exit-after-steps` was reached),
//! 1 an error, 2 the run refused this simulator, 130 stopped by a signal.

mod rendezvous;

use std::sync::atomic::AtomicU64;
use std::sync::Arc;

use clap::Parser;
use fgrl_ipc::agent::AgentDecl;
use fgrl_ipc::client::{serve, ClientError, ClientOptions};
use fgrl_ipc::profiler::Profiler;
use fgrl_ipc::protocol::{MAX_SLOTS, PROTOCOL_VERSION};
use fgrl_sim::Env;

use rendezvous::{BadValue, ExitAfter, Rendezvous};

/// Serves the rendezvous task to an fgrl run started with
/// `fgrl launch configs/external/rendezvous.toml`.
#[derive(Parser, Debug)]
#[command(name = "fgrl-external-sim", version)]
struct Args {
    /// Run id to join (`fgrl launch` prints it); default: $FGRL_RUN_ID.
    #[arg(long)]
    run_id: Option<String>,
    /// Environment slots hosted by this process (1 to 64).
    #[arg(long, default_value_t = 4)]
    slots: usize,
    /// Point masses (nodes of the chain).
    #[arg(long, default_value_t = 6)]
    nodes: usize,
    /// TEST ONLY: append K zeros to every node's observation, so that the
    /// declaration is wrong and the run refuses this simulator.
    #[arg(long, value_name = "K", default_value_t = 0)]
    obs_dim_extra: usize,
    /// TEST ONLY: announce this protocol version instead of the real one
    /// (anything else is refused).
    #[arg(long, value_name = "V", default_value_t = PROTOCOL_VERSION)]
    protocol_version: u32,
    /// TEST ONLY: leave (exit code 0, no goodbye) after S environment steps
    /// of all slots together, in the middle of an episode.
    #[arg(long, value_name = "S")]
    exit_after_steps: Option<u64>,
    /// TEST ONLY: at the S-th environment step of all slots together, send
    /// a bad value once (`--bad-value` and `--bad-field`); the run must drop
    /// this session and run its episodes again.
    #[arg(long, value_name = "S")]
    bad_value_at_step: Option<u64>,
    /// TEST ONLY: the bad value: nan, inf or -inf.
    #[arg(long, default_value = "nan")]
    bad_value: String,
    /// TEST ONLY: where the bad value goes: reward or observation.
    #[arg(long, default_value = "reward")]
    bad_field: String,
}

const ME: &str = "fgrl-external-sim";

fn main() {
    // fgrl-ipc reports through `tracing` (a lost policy, a refused join):
    // print its events on stderr, filtered by RUST_LOG (default info).
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    std::process::exit(run(args));
}

fn run(args: Args) -> i32 {
    let run_id = args.run_id.or_else(|| std::env::var("FGRL_RUN_ID").ok());
    let Some(run_id) = run_id.filter(|s| !s.is_empty()) else {
        eprintln!("{ME}: no run id: pass --run-id ID or set FGRL_RUN_ID (`fgrl launch` prints the run id)");
        return 1;
    };
    if args.slots == 0 || args.slots > MAX_SLOTS {
        eprintln!(
            "{ME}: --slots {}: a simulator hosts 1 to {MAX_SLOTS} slots",
            args.slots
        );
        return 1;
    }
    if args.nodes == 0 {
        eprintln!("{ME}: --nodes must be at least 1");
        return 1;
    }
    let exit_after = args.exit_after_steps.map(|limit| ExitAfter {
        steps: Arc::new(AtomicU64::new(0)),
        limit,
    });
    let bad_value = match args.bad_value_at_step {
        None => None,
        Some(at) => {
            let value = match args.bad_value.as_str() {
                "nan" => f32::NAN,
                "inf" => f32::INFINITY,
                "-inf" => f32::NEG_INFINITY,
                other => {
                    eprintln!("{ME}: --bad-value {other:?}: use nan, inf or -inf");
                    return 1;
                }
            };
            let reward = match args.bad_field.as_str() {
                "reward" => true,
                "observation" => false,
                other => {
                    eprintln!("{ME}: --bad-field {other:?}: use reward or observation");
                    return 1;
                }
            };
            Some(BadValue {
                steps: Arc::new(AtomicU64::new(0)),
                at,
                reward,
                value,
            })
        }
    };
    let mut envs: Vec<Box<dyn Env>> = (0..args.slots)
        .map(|_| {
            Box::new(
                Rendezvous::new(args.nodes, args.obs_dim_extra, exit_after.clone())
                    .with_bad_value(bad_value.clone()),
            ) as Box<dyn Env>
        })
        .collect();
    let spec = envs[0].spec().clone();
    let agent = AgentDecl::of_spec(&format!("{ME} {}", spec.name), &spec);
    // FGRL_SEAT and FGRL_MANAGED=1 when `fgrl launch` started this process
    // (processes.external.command); any free external seat otherwise.
    let mut opts = ClientOptions::from_env();
    opts.protocol_version = args.protocol_version;
    let mut prof = Profiler::new("external", opts.seat.unwrap_or(0), None);
    eprintln!(
        "{ME}: joining run {run_id} with {} slot(s) of {} ({} nodes × {} observation values, {} action values)",
        args.slots,
        spec.name,
        spec.num_nodes(),
        spec.obs_dim,
        spec.action_space.row_width()
    );
    match serve(&run_id, &mut envs, &agent, &opts, &mut prof) {
        Ok(()) => {
            eprintln!("{ME}: run {run_id} is over");
            0
        }
        Err(e) if e.is_stop() => 130,
        Err(e @ ClientError::Refused { .. }) => {
            eprintln!("{ME}: {e}");
            2
        }
        Err(e) => {
            eprintln!("{ME}: {e}");
            1
        }
    }
}
