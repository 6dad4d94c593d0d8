//! `fgrl sim`: a simulator of the run config's environment, served by
//! [`fgrl_ipc::client::serve`].

use std::path::PathBuf;

use fgrl_ipc::agent::AgentDecl;
use fgrl_ipc::client::{self as sim_client, ClientError, ClientOptions};
use fgrl_ipc::profiler::Profiler;

use super::{pin_to_cpu, sim_cpu, RoleError, STARTUP_TIMEOUT};
use crate::config::RunConfig;
use crate::processes::ProcessGraph;
use crate::rollout::EnvPrototype;

/// Runs a simulator of the config's environment until the run is over:
/// seat `index` of `processes.sim` (`fgrl launch`'s), or with `None` any
/// free external seat. Its latency counters go to `profile_dir` (see
/// [`fgrl_ipc::profiler`]) at checkpoints and when it stops. `managed`: started
/// by `fgrl launch`, which restarts it when it dies.
pub fn run_sim(
    run_id: &str,
    config: &RunConfig,
    index: Option<usize>,
    managed: bool,
    profile_dir: Option<PathBuf>,
) -> Result<(), RoleError> {
    let graph = ProcessGraph::from_config(config)?;
    if let Some(index) = index.filter(|&i| i >= graph.simulators) {
        return Err(RoleError::Invalid(format!(
            "--index {index}: processes.sim.count is {}",
            graph.simulators
        )));
    }
    let proto = EnvPrototype::new(&config.env)?;
    if proto.is_external() {
        return Err(RoleError::Invalid(format!(
            "env.kind = \"external\": environment {:?} runs in its own simulator, not in `fgrl sim`",
            proto.spec().name
        )));
    }
    if let (true, Some(i)) = (graph.pins(), index) {
        pin_to_cpu(sim_cpu(i, graph.policy_threads), "sim");
    }
    let mut envs: Vec<_> = (0..graph.slots).map(|_| proto.instantiate()).collect();
    let name = index.map_or("fgrl sim".to_string(), |i| format!("fgrl sim {i}"));
    let agent = AgentDecl::of_spec(&name, proto.spec());
    let opts = ClientOptions {
        seat: index,
        managed,
        join_timeout: STARTUP_TIMEOUT,
        profile_every: config.run.checkpoint_every,
        ..ClientOptions::default()
    };
    let mut prof = Profiler::new("sim", index.unwrap_or(graph.simulators), profile_dir);
    let r = sim_client::serve(run_id, &mut envs, &agent, &opts, &mut prof);
    prof.write();
    r.map_err(|e| match e {
        ClientError::Ipc(e) => RoleError::Ipc(e),
        e => RoleError::Client(e),
    })
}
