//! Runs that fail for a reason a restart cannot fix end, in bounded time and
//! with a message, instead of looping: a non-finite return reaching the
//! trainer, and a process that dies at every start however slowly.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use fgrl_ipc::protocol::{
    returns_kind, EpisodeReturn, ParamsHeader, Phase, ReturnsHeader, MAX_LEVELS,
};
use fgrl_ipc::{channels, RunNode, LIVENESS_TICK};

const FGRL: &str = env!("CARGO_BIN_EXE_fgrl");

fn workspace() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap()
}

fn config() -> PathBuf {
    workspace().join("configs/launch/clustering-fgnn.toml")
}

const SETS: &[&str] = &[
    "--set",
    "optimizer.population=8",
    "--set",
    "run.eval_episodes=2",
    "--set",
    "run.generations=5",
];

/// Waits for `child` at most `limit`; kills it and fails the test beyond.
fn wait_bounded(child: &mut std::process::Child, limit: Duration) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if t0.elapsed() > limit {
            child.kill().ok();
            child.wait().ok();
            panic!("still running after {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn stderr_of(child: &mut std::process::Child) -> String {
    use std::io::Read;
    let mut s = String::new();
    child.stderr.take().unwrap().read_to_string(&mut s).ok();
    s
}

/// A stand-in policy process that answers the first batch with a NaN
/// return in job 1: what a simulator's NaN reward did before the policy
/// checked every batch. The trainer must stop with the "restart cannot
/// help" code, name the value, and leave the checkpoint it had.
#[test]
fn a_nan_return_stops_the_trainer_with_its_checkpoint_intact() {
    let tmp = tempfile::tempdir().unwrap();
    let run_id = format!("fgrl_test_nan_{}", std::process::id());
    let run_dir = tmp.path().join("run");
    let mut trainer = Command::new(FGRL)
        .args(["trainer", "--run-id", &run_id, "--quiet", "--config"])
        .arg(config())
        .args(SETS)
        .arg("--out")
        .arg(&run_dir)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();

    let node = RunNode::open(&run_id, "policy").unwrap();
    // The channels as the trainer opens them (processes.policy.batch_queue
    // at its default): whoever comes first creates them.
    let queue = fgrl_ipc::protocol::service::SUBSCRIBER_MAX_BUFFER_SIZE;
    let params = node
        .receiver_with::<f32, ParamsHeader>(channels::PARAMS, channels::params_ports(queue))
        .unwrap();
    let returns = node
        .sender_with::<EpisodeReturn, ReturnsHeader>(
            channels::RETURNS,
            64,
            channels::returns_ports(queue),
        )
        .unwrap();
    let hello = |has: Option<&ParamsHeader>| {
        returns
            .send(0, |_| ReturnsHeader {
                kind: returns_kind::HELLO,
                has_batch: has.is_some() as u32,
                policy_session: 7,
                trainer_session: has.map_or(0, |h| h.trainer_session),
                generation: has.map_or(0, |h| h.generation),
                phase: has.map_or(Phase::Train as u32, |h| h.phase),
                ..ReturnsHeader::default()
            })
            .unwrap()
    };
    let t0 = Instant::now();
    let batch = loop {
        assert!(t0.elapsed() < Duration::from_secs(60), "no batch came");
        if returns.connected() {
            hello(None);
        }
        if let Some(s) = params.try_receive().unwrap() {
            break *s.user_header();
        }
        node.sleep(LIVENESS_TICK).unwrap();
    };
    hello(Some(&batch));
    let jobs = batch.num_jobs();
    returns
        .send(jobs, |out| {
            for (j, r) in out.iter_mut().enumerate() {
                r.tag = batch.job(j).tag;
                r.steps = 1;
                r.returns = [0.5; MAX_LEVELS];
            }
            out[1].returns[0] = f64::NAN;
            ReturnsHeader {
                kind: returns_kind::RETURNS,
                num_levels: batch.num_levels,
                num_episodes: jobs as u32,
                policy_session: 7,
                trainer_session: batch.trainer_session,
                generation: batch.generation,
                phase: batch.phase,
                ..ReturnsHeader::default()
            }
        })
        .unwrap();

    let status = wait_bounded(&mut trainer, Duration::from_secs(30));
    let err = stderr_of(&mut trainer);
    assert_eq!(status.code(), Some(fgrl_runtime::exit::FATAL), "{err}");
    assert!(
        err.contains(
            "generation 0: the training episode 1 of parameter set 0 returned NaN at level 0"
        ),
        "{err}"
    );
    assert!(err.contains("checkpoint"), "{err}");
    // The checkpoint is the one written at the start: resumable at generation 0.
    let ck = fgrl_trainer::checkpoint::FileCheckpointer::new(run_dir.join("checkpoint.msgpack"));
    use fgrl_trainer::checkpoint::Checkpointer;
    let ck = ck.load().unwrap().expect("a checkpoint");
    assert_eq!(ck.generation, 0);
    drop((params, returns, node));
    fgrl_ipc::cleanup_dead_nodes(&run_id).ok();
    fgrl_ipc::remove_run_files(&run_id, Duration::ZERO).ok();
}

/// An external simulator that dies 1.5 s after every start: slower than
/// the restart window of 1 s, so only the count of failed starts in a row
/// (no generation completed in between) can stop the run.
#[test]
fn a_process_that_dies_slowly_at_every_start_stops_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let run_dir = tmp.path().join("run");
    let mut launch = Command::new(FGRL)
        .arg("launch")
        .arg(workspace().join("configs/external/rendezvous.toml"))
        .args(["--quiet", "--out"])
        .arg(&run_dir)
        .args([
            "--set",
            "processes.max_restarts=2",
            "--set",
            "processes.restart_window=1",
            "--set",
            r#"processes.external.command=["sh", "-c", "sleep 1.5; exit 1"]"#,
        ])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let status = wait_bounded(&mut launch, Duration::from_secs(40));
    let err = stderr_of(&mut launch);
    assert!(!status.success(), "{err}");
    assert!(
        err.contains(
            "external simulator 0 died 3 times in a row without the run completing a generation"
        ),
        "{err}"
    );
}
