//! The `fgrl` command.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use fgrl_runtime::bench::run_suite;
use fgrl_runtime::bench::suite::ClusteringBench;
use fgrl_runtime::config::RunConfig;
use fgrl_runtime::exit;
use fgrl_runtime::metrics::GenerationRecord;
use fgrl_runtime::train::{eval_run, Experiment};
use fgrl_runtime::trajectory::write_trajectory;

#[derive(Parser)]
#[command(
    name = "fgrl",
    version,
    about = "Feudal Graph Reinforcement Learning: train pyramids of policies with per-level CMA-ES"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Start a training run from a config file.
    Train {
        /// Run config (TOML).
        config: PathBuf,
        /// Override a config value, e.g. `--set env.beta=4` (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Master seed (same as `--set run.seed=N`).
        #[arg(long)]
        seed: Option<u64>,
        /// Run folder (default: runs/NAME-sSEED-YYYYMMDD-HHMMSS, UTC).
        #[arg(long)]
        out: Option<PathBuf>,
        /// No progress bar; print one line per generation.
        #[arg(long)]
        quiet: bool,
    },
    /// Continue a run from its latest checkpoint.
    Resume {
        /// Run folder.
        run_dir: PathBuf,
        /// New limits (the run folder's config keeps them).
        #[command(flatten)]
        limits: fgrl_runtime::cli::LimitArgs,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Re-evaluate the best parameters of a run.
    Eval {
        /// Run folder.
        run_dir: PathBuf,
        /// Evaluation episodes.
        #[arg(long, default_value_t = 64)]
        episodes: usize,
        /// Seed of the evaluation episodes.
        #[arg(long, default_value_t = 12345)]
        seed: u64,
        /// Also write the first evaluation episode step by step to this file
        /// (JSON lines: a header, then qpos, actions, rewards and goals per step).
        #[arg(long, value_name = "FILE")]
        trajectory: Option<PathBuf>,
    },
    /// Run a grid of training runs from a sweep file (resumable: run it again to continue).
    Sweep {
        /// Sweep file (TOML): a base config, axes of values, variants, seeds.
        sweep: PathBuf,
        /// Sweep folder (default: the file's `sweep.out`, else runs/sweeps/NAME).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Cells at once (default: the file's `sweep.parallel`, else cores / threads).
        #[arg(long)]
        parallel: Option<usize>,
        /// List the cells and their state, run nothing.
        #[arg(long)]
        dry_run: bool,
        /// No progress bar; one line per cell event.
        #[arg(long)]
        quiet: bool,
        /// Run only the cells whose names match (comma-separated; `*` is a
        /// wildcard, e.g. `walker-*,*-s2`); the others keep their state.
        #[arg(long, value_delimiter = ',', value_name = "PATTERNS")]
        only: Vec<String>,
    },
    /// Write DIR/report/: learning curves (SVG, PNG), the paper-style table
    /// (markdown, CSV) and index.html, for a run folder or a sweep folder;
    /// several folders (the sessions of one sweep, with --out) make one
    /// report, a run of one name taken where it went furthest.
    Report {
        /// Run folders or sweep folders (several need --out).
        #[arg(required = true, num_args = 1..)]
        dirs: Vec<PathBuf>,
        /// Where to write the report (default: DIR/report).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Also copy each run's config.toml, metrics.csv and run.json into
        /// OUT/runs with a sweep index: a folder fgrl report reads, small
        /// enough to commit, so later sessions' seeds join the same table.
        #[arg(long)]
        keep_runs: bool,
    },
    /// Turn a MuJoCo trajectory (`fgrl eval RUN --trajectory FILE`) into a
    /// self-contained HTML page to watch and a filmstrip PNG.
    #[cfg(feature = "mujoco")]
    Render {
        /// Trajectory file (JSON lines).
        trajectory: PathBuf,
        /// Output folder (default: beside the trajectory).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Model file (default: the one of the run's env config).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Frames in the filmstrip.
        #[arg(long, default_value_t = 8)]
        frames: usize,
    },
    /// Analyses: the goals and the gait of a trajectory (`fgrl eval RUN
    /// --trajectory FILE`), how far workers can reach their goals, the
    /// step-size sensitivity of a config.
    Analyse {
        #[command(subcommand)]
        what: Analysis,
    },
    /// Start a run as separate trainer, policy and simulator processes over shared memory.
    Launch(fgrl_runtime::cli::LaunchArgs),
    /// A simulator process of a launched run.
    Sim(fgrl_runtime::cli::SimArgs),
    /// The policy process of a launched run.
    Policy(fgrl_runtime::cli::PolicyArgs),
    /// The trainer process of a launched run.
    Trainer(fgrl_runtime::cli::TrainerArgs),
    /// Train with the episodes spread over worker hosts (`fgrl host`) joined over zenoh.
    Cluster(fgrl_runtime::cluster::cli::ClusterArgs),
    /// A worker host of a `fgrl cluster` run: its own policy and simulators.
    Host(fgrl_runtime::cluster::cli::HostArgs),
    /// The serving process of a worker host (started by `fgrl host`).
    #[command(hide = true)]
    HostWorker(fgrl_runtime::cluster::cli::HostWorkerArgs),
    /// Latency profile of a launched run: p50/p90/p99/max per hop and per
    /// process, and a Chrome trace (Perfetto) of a window of steps.
    Profile {
        /// Run folder of `fgrl launch` (or its profile/ folder).
        run_dir: PathBuf,
        /// Where to write the trace (default: RUN_DIR/profile/trace.json).
        #[arg(long)]
        trace: Option<PathBuf>,
    },
    /// The peer of `fgrl bench runtime`'s ping-pong (started by the bench).
    #[command(hide = true)]
    BenchPeer {
        /// Run id of the bench.
        #[arg(long)]
        run_id: String,
    },
    /// The simulator of `fgrl bench chaos` that sends bad values (started by the bench).
    #[command(hide = true)]
    BenchChaosSim {
        /// Run id of the soaked run.
        #[arg(long)]
        run_id: String,
        /// Its config.
        #[arg(long)]
        config: PathBuf,
        /// Send no bad values (the undisturbed run).
        #[arg(long)]
        clean: bool,
    },
    /// Run a benchmark suite (clustering, cmaes, mujoco, runtime, faults, chaos, cluster) and write JSON lines (chaos: a soak of --seconds, default 60).
    Bench {
        /// Suite name.
        suite: String,
        /// Run config the suite measures (default: configs/clustering/fgnn.toml;
        /// for mujoco the folder `configs`, i.e. its walker, humanoid, cheetah
        /// and hopper configs; for runtime and cluster configs/launch/walker-fgnn.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Generations timed for the per-stage split.
        #[arg(long, default_value_t = 10)]
        generations: u64,
        /// Seconds per throughput measurement.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// Largest n for full-covariance CMA-ES timings.
        #[arg(long, default_value_t = 5519)]
        full_max_dim: usize,
        /// Output file (default: runs/bench/SUITE.jsonl).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum Analysis {
    /// The paper's goal analysis: goals received by pairs of symmetric nodes,
    /// embedded with 1-D t-SNE, against time (SVG, PNG and CSV).
    Goals {
        /// Trajectory file.
        trajectory: PathBuf,
        /// Pairs NODE:NODE of one level (default: every left/right pair).
        #[arg(long, value_delimiter = ',')]
        pairs: Vec<String>,
        /// Output folder (default: beside the trajectory).
        #[arg(long)]
        out: Option<PathBuf>,
        /// t-SNE perplexity.
        #[arg(long, default_value_t = 30.0)]
        perplexity: f32,
        /// Running mean over this many steps (the paper: 50).
        #[arg(long, default_value_t = 50)]
        smooth: usize,
    },
    /// How far each worker's own action can turn its state change towards
    /// its goal, step by step, in one evaluation episode of a MuJoCo run's
    /// best parameters (can the workers follow their goals at all?).
    #[cfg(feature = "mujoco")]
    Reach {
        /// Run folder (or sweep cell).
        run_dir: PathBuf,
        /// Evaluation seed (the episode of `fgrl eval --seed SEED`).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Candidate actions per worker and step, evenly over [-1, 1].
        #[arg(long, default_value_t = 21)]
        actions: usize,
        /// Write the per-worker table as CSV here.
        #[arg(long)]
        csv: Option<PathBuf>,
    },
    /// Whether a MuJoCo agent's left and right limbs move together (a hop)
    /// or in turn (a walk): their joint angles' correlation, lag and phase
    /// over a trajectory (`fgrl eval RUN --trajectory FILE`).
    #[cfg(feature = "mujoco")]
    Gait {
        /// Trajectory file.
        trajectory: PathBuf,
        /// Pairs NODE:NODE (default: every left/right pair).
        #[arg(long, value_delimiter = ',')]
        pairs: Vec<String>,
        /// Write the per-pair table as CSV here.
        #[arg(long)]
        csv: Option<PathBuf>,
    },
    /// How much a CMA-ES step size changes each level's outputs at a fresh
    /// run's means (argmax goals or actions changed; relative change of
    /// vectors), to choose `optimizer.sigma0`.
    Sigma {
        /// Run config (TOML).
        config: PathBuf,
        /// Override a config value (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Step sizes to measure.
        #[arg(long, value_delimiter = ',', default_values_t = [0.01, 0.02, 0.05, 0.1, 0.25, 0.5])]
        sigmas: Vec<f64>,
        /// Initial means (run seeds SEED, SEED+1, ...).
        #[arg(long, default_value_t = 4)]
        means: usize,
        /// Candidates per mean, level and step size.
        #[arg(long, default_value_t = 8)]
        perturbations: usize,
        /// Longest reference episode in steps.
        #[arg(long, default_value_t = 200)]
        steps: usize,
        /// Also find, per level, the step size giving this change.
        #[arg(long)]
        target: Option<f64>,
        /// Write the table as CSV here.
        #[arg(long)]
        csv: Option<PathBuf>,
    },
}

fn main() {
    if let Err(e) = real_main() {
        eprintln!("fgrl: error: {e:#}");
        std::process::exit(exit::ERROR);
    }
}

impl Command {
    /// How this process names itself in the run's event file.
    fn process_name(&self) -> &'static str {
        match self {
            Command::Launch(_) => "launch",
            Command::Sim(_) | Command::BenchChaosSim { .. } => "sim",
            Command::Policy(_) => "policy",
            Command::Trainer(_) => "trainer",
            Command::Cluster(_) => "cluster",
            Command::Host(_) => "host",
            Command::HostWorker(_) => "host-worker",
            _ => "fgrl",
        }
    }
}

/// First Ctrl-C: finish the current generation, checkpoint, stop. Second: stop now
/// (the previous checkpoint is intact; resume repeats the unfinished generation).
fn install_ctrl_c() -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let presses = Arc::new(AtomicUsize::new(0));
    let s = stop.clone();
    ctrlc::set_handler(move || {
        if presses.fetch_add(1, Ordering::SeqCst) == 0 {
            eprintln!("\nfgrl: stopping after this generation (Ctrl-C again to stop at once)");
            s.store(true, Ordering::SeqCst);
        } else {
            eprintln!("\nfgrl: stopped; resume repeats the unfinished generation");
            std::process::exit(exit::INTERRUPTED);
        }
    })
    .context("installing the Ctrl-C handler")?;
    Ok(stop)
}

fn real_main() -> Result<()> {
    let cli = Cli::parse();
    fgrl_runtime::logging::init(cli.command.process_name());
    let code = match cli.command {
        Command::Launch(a) => fgrl_runtime::cli::launch_cmd(a)?,
        Command::Sim(a) => fgrl_runtime::cli::sim(a)?,
        Command::Policy(a) => fgrl_runtime::cli::policy(a)?,
        Command::Trainer(a) => fgrl_runtime::cli::trainer(a)?,
        Command::Cluster(a) => fgrl_runtime::cluster::cli::cluster_cmd(a)?,
        Command::Host(a) => fgrl_runtime::cluster::cli::host_cmd(a)?,
        Command::HostWorker(a) => fgrl_runtime::cluster::cli::host_worker_cmd(a)?,
        Command::BenchPeer { run_id } => {
            fgrl_runtime::bench::runtime::peer(&run_id)?;
            exit::OK
        }
        Command::BenchChaosSim {
            run_id,
            config,
            clean,
        } => {
            fgrl_runtime::bench::chaos::chaos_sim_process(&run_id, &config, clean)?;
            exit::OK
        }
        other => return run_command(other),
    };
    std::process::exit(code);
}

fn run_command(command: Command) -> Result<()> {
    match command {
        Command::Launch(_)
        | Command::Sim(_)
        | Command::Policy(_)
        | Command::Trainer(_)
        | Command::Cluster(_)
        | Command::Host(_)
        | Command::HostWorker(_)
        | Command::BenchPeer { .. }
        | Command::BenchChaosSim { .. } => {
            unreachable!("handled in real_main")
        }
        Command::Sweep {
            sweep,
            out,
            parallel,
            dry_run,
            quiet,
            only,
        } => sweep_cmd(&sweep, out, parallel, dry_run, quiet, &only),
        Command::Report {
            dirs,
            out,
            keep_runs,
        } => report_cmd(&dirs, out.as_deref(), keep_runs),
        #[cfg(feature = "mujoco")]
        Command::Render {
            trajectory,
            out,
            model,
            frames,
        } => render_cmd(&trajectory, out.as_deref(), model.as_deref(), frames),
        Command::Analyse { what } => analyse_cmd(what),
        Command::Profile { run_dir, trace } => {
            let (table, path) = fgrl_runtime::profile::profile_cmd(&run_dir, trace.as_deref())?;
            print!("{table}");
            println!("trace: {}", path.display());
            Ok(())
        }
        Command::Train {
            config,
            set,
            seed,
            out,
            quiet,
        } => train_cmd(&config, set, seed, out, quiet),
        Command::Resume {
            run_dir,
            limits: new_limits,
            quiet,
        } => {
            let stop = install_ctrl_c()?;
            let mut exp = Experiment::resume_with(&run_dir, new_limits.into())?;
            if let Some(key) = exp.limit_reached() {
                // Say so rather than print "done" for a run that ran nothing.
                eprintln!(
                    "fgrl: {} has already reached its limit {key} at generation {}{}; \
                     nothing to run (raise it with --generations, --max-env-steps or \
                     --max-train-env-steps)",
                    run_dir.display(),
                    exp.generation(),
                    limits(exp.config())
                );
                // Runs no generation; marks the folder finished again.
                exp.run(&stop, |_| {})?;
                return Ok(());
            }
            eprintln!(
                "fgrl: resuming {} at generation {}{}",
                run_dir.display(),
                exp.generation(),
                limits(exp.config())
            );
            drive(&mut exp, &stop, quiet)
        }
        Command::Eval {
            run_dir,
            episodes,
            seed,
            trajectory,
        } => eval_cmd(&run_dir, episodes, seed, trajectory.as_deref()),
        Command::Bench {
            suite,
            config,
            generations,
            seconds,
            full_max_dim,
            out,
        } => {
            let out = out.unwrap_or_else(|| PathBuf::from(format!("runs/bench/{suite}.jsonl")));
            let config = config.unwrap_or_else(|| {
                PathBuf::from(match suite.as_str() {
                    "mujoco" => "configs",
                    "runtime" | "cluster" => "configs/launch/walker-fgnn.toml",
                    "faults" | "chaos" => "configs/launch/clustering-fgnn.toml",
                    _ => "configs/clustering/fgnn.toml",
                })
            });
            run_suite(
                &suite,
                &ClusteringBench {
                    config: &config,
                    generations,
                    seconds,
                    full_max_dim,
                    out: &out,
                },
            )
        }
    }
}

fn report_cmd(dirs: &[PathBuf], out: Option<&Path>, keep_runs: bool) -> Result<()> {
    let out = match (out, dirs) {
        (Some(o), _) => fgrl_runtime::report::report_all_to(dirs, o, keep_runs)?,
        (None, [dir]) => fgrl_runtime::report::report_all_to(dirs, &dir.join("report"), keep_runs)?,
        (None, _) => anyhow::bail!(
            "fgrl report: a report of {} folders needs --out (where to write it)",
            dirs.len()
        ),
    };
    print!("{}", out.table_markdown);
    println!(
        "report: {} ({} files; open {})",
        out.dir.display(),
        out.files.len(),
        out.dir.join("index.html").display()
    );
    Ok(())
}

#[cfg(feature = "mujoco")]
fn render_cmd(
    trajectory: &Path,
    out: Option<&Path>,
    model: Option<&Path>,
    frames: usize,
) -> Result<()> {
    let r = fgrl_runtime::render::render(trajectory, out, model, frames)?;
    println!(
        "rendered {} frames (the torso moved {:.2} m): {} and {}",
        r.frames,
        r.distance,
        r.html.display(),
        r.filmstrip.display()
    );
    Ok(())
}

fn analyse_cmd(what: Analysis) -> Result<()> {
    match what {
        Analysis::Goals {
            trajectory,
            pairs,
            out,
            perplexity,
            smooth,
        } => {
            let a = fgrl_runtime::analyse::analyse_goals(
                &trajectory,
                &pairs,
                out.as_deref(),
                perplexity,
                smooth,
            )?;
            for p in &a.pairs {
                println!("pair {p}");
            }
            println!(
                "figure {} (and .png), data {}",
                a.figure.display(),
                a.csv.display()
            );
            Ok(())
        }
        #[cfg(feature = "mujoco")]
        Analysis::Reach {
            run_dir,
            seed,
            actions,
            csv,
        } => {
            let r = fgrl_runtime::reach::reach(&run_dir, seed, actions)?;
            println!(
                "{}: one evaluation episode ({} steps), {} candidate actions per worker and step; the workers' intrinsic reward {:.3} per step; replay check {:.1e}",
                run_dir.display(),
                r.steps,
                r.actions,
                r.intrinsic_per_step,
                r.replay_error
            );
            print!("{}", r.markdown());
            write_table_csv(csv.as_deref(), &r.csv())
        }
        #[cfg(feature = "mujoco")]
        Analysis::Gait {
            trajectory,
            pairs,
            csv,
        } => {
            let g = fgrl_runtime::gait::analyse_gait(&trajectory, &pairs)?;
            println!(
                "{}: {} steps, return {:.1}, distance {:.2} m; joint angles of each left/right pair",
                trajectory.display(),
                g.steps,
                g.episode_return,
                g.distance
            );
            print!("{}", g.markdown());
            write_table_csv(csv.as_deref(), &g.csv())
        }
        Analysis::Sigma {
            config,
            set,
            sigmas,
            means,
            perturbations,
            steps,
            target,
            csv,
        } => {
            let cfg = RunConfig::load(&config, &set)?;
            let opts = fgrl_runtime::sensitivity::SensitivityOptions {
                sigmas,
                means,
                perturbations,
                steps,
                target,
            };
            let r = fgrl_runtime::sensitivity::measure(&cfg, &opts)?;
            println!(
                "{}: change of each level's outputs at a fresh run's means ({} means x {} candidates, {} reference steps; the config's sigma0 = {})",
                config.display(),
                means,
                perturbations,
                r.reference_steps,
                r.config_sigma0
            );
            print!("{}", r.markdown());
            write_table_csv(csv.as_deref(), &r.csv())
        }
    }
}

/// Writes an analysis's table as CSV when asked to (`--csv PATH`).
fn write_table_csv(path: Option<&Path>, text: &str) -> Result<()> {
    if let Some(path) = path {
        std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))?;
        println!("csv {}", path.display());
    }
    Ok(())
}

fn train_cmd(
    config: &Path,
    mut set: Vec<String>,
    seed: Option<u64>,
    out: Option<PathBuf>,
    quiet: bool,
) -> Result<()> {
    if let Some(s) = seed {
        set.push(format!("run.seed={s}"));
    }
    let cfg = RunConfig::load(config, &set)?;
    if let fgrl_runtime::config::EnvConfig::External(e) = &cfg.env {
        anyhow::bail!(
            "{}: env.kind = \"external\" ({:?}): its simulators run in other processes; train it with `fgrl launch {}`",
            config.display(),
            e.name,
            config.display()
        );
    }
    for note in cfg.notes() {
        eprintln!("fgrl: note: {note}");
    }
    let dir = out.unwrap_or_else(|| default_run_dir(&cfg));
    let stop = install_ctrl_c()?;
    let mut exp = Experiment::create(cfg, &dir)?;
    eprintln!(
        "fgrl: run folder {} ({} levels, parameters per level {:?})",
        dir.display(),
        exp.policy().num_levels(),
        exp.policy().param_counts()
    );
    drive(&mut exp, &stop, quiet)
}

fn eval_cmd(run_dir: &Path, episodes: usize, seed: u64, trajectory: Option<&Path>) -> Result<()> {
    let (best, s) = eval_run(run_dir, episodes, seed)?;
    println!("run: {}", run_dir.display());
    println!("best parameters: generation {}", best.generation);
    println!("episodes: {}", s.episodes);
    let r: Vec<String> = s.returns.iter().map(|v| format!("{v:.4}")).collect();
    println!(
        "return per level: [{}] (top level: {:.4})",
        r.join(", "),
        s.returns.last().unwrap_or(&f64::NAN)
    );
    if s.success.is_finite() {
        println!("success rate: {:.1}%", 100.0 * s.success);
    }
    if s.nmi_median.is_finite() {
        println!("NMI: median {:.4}, mean {:.4}", s.nmi_median, s.nmi_mean);
    }
    if let Some(path) = trajectory {
        let t = write_trajectory(run_dir, seed, path)?;
        println!(
            "trajectory: {} steps written to {} (top-level return {:.4})",
            t.steps,
            t.path.display(),
            t.returns.last().unwrap_or(&f64::NAN)
        );
    }
    Ok(())
}

fn hms(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match s {
        s if s >= 3600 => format!("{}h{:02}m", s / 3600, (s % 3600) / 60),
        s if s >= 60 => format!("{}m{:02}s", s / 60, s % 60),
        s => format!("{s}s"),
    }
}

fn sweep_cmd(
    path: &Path,
    out: Option<PathBuf>,
    parallel: Option<usize>,
    dry_run: bool,
    quiet: bool,
    only: &[String],
) -> Result<()> {
    use fgrl_runtime::sweep::{self, SweepPlan, SweepSpec};
    let spec = SweepSpec::load(path)?;
    let dir = out
        .or_else(|| spec.out.clone())
        .unwrap_or_else(|| Path::new("runs/sweeps").join(&spec.name));
    let plan = SweepPlan::prepare(spec, &dir)?;
    let parallel = parallel.unwrap_or_else(|| plan.default_parallel());
    let selected = plan
        .index
        .cells
        .iter()
        .filter(|c| sweep::cell_selected(&c.name, only))
        .count();
    if selected == 0 {
        let names: Vec<&str> = plan.index.cells.iter().map(|c| c.name.as_str()).collect();
        anyhow::bail!(
            "--only {}: no cell of {} matches (its cells: {})",
            only.join(","),
            path.display(),
            names.join(", ")
        );
    }
    if dry_run {
        for c in plan
            .index
            .cells
            .iter()
            .filter(|c| sweep::cell_selected(&c.name, only))
        {
            println!(
                "{:<40} {:<12} {:>6} generations {:>12} steps",
                c.name,
                format!("{:?}", c.status).to_lowercase(),
                c.generations_done,
                c.env_steps_done
            );
        }
        println!(
            "{} cells in {}, {parallel} at once with {} thread(s) each",
            plan.index.cells.len(),
            dir.display(),
            plan.spec.threads
        );
        return Ok(());
    }
    eprintln!(
        "fgrl sweep: {selected} of {} cells in {}, {parallel} at once with {} thread(s) each",
        plan.index.cells.len(),
        dir.display(),
        plan.spec.threads
    );
    let stop = install_ctrl_c()?;
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        let b = ProgressBar::new(1000);
        b.set_style(
            ProgressStyle::with_template("{spinner} sweep [{bar:30}] {elapsed_precise} {msg}")
                .expect("valid template")
                .progress_chars("=> "),
        );
        b.enable_steady_tick(std::time::Duration::from_millis(500));
        b
    };
    let lines = bar.is_hidden();
    let observe = |p: &sweep::SweepProgress| {
        let eta = p.eta_seconds.map_or("?".to_string(), hms);
        let failed = if p.failed > 0 {
            format!(", {} failed", p.failed)
        } else {
            String::new()
        };
        let msg = format!(
            "cells: {} done, {} running, {} left{failed} | ETA {eta}",
            p.done, p.running, p.left
        );
        bar.set_position((p.fraction * 1000.0) as u64);
        bar.set_message(msg.clone());
        if let Some(e) = &p.event {
            if lines {
                eprintln!("{e} ({msg})");
            } else {
                bar.println(e);
            }
        }
    };
    let outcome = sweep::run(&plan, parallel, only, &stop, &observe)?;
    bar.finish();
    let d = dir.display();
    if outcome.complete {
        eprintln!("fgrl sweep: done; report with `fgrl report {d}`");
        Ok(())
    } else {
        eprintln!("fgrl sweep: interrupted; run the same command again to continue");
        std::process::exit(exit::INTERRUPTED);
    }
}

fn default_run_dir(cfg: &RunConfig) -> PathBuf {
    fgrl_runtime::run_folder::default_dir(cfg)
}

fn describe(r: &GenerationRecord) -> String {
    let mut s = format!(
        "eval return {:.3}",
        r.eval_return.last().copied().unwrap_or(f64::NAN)
    );
    if r.eval_success.is_finite() {
        s += &format!(
            " | success {:.0}% (last 20: {:.0}%)",
            100.0 * r.eval_success,
            100.0 * r.success_running20
        );
    }
    if r.eval_nmi_median.is_finite() {
        s += &format!(" | NMI {:.2}", r.eval_nmi_median);
    }
    s += &format!(" | {:.2}s/gen", r.wall_seconds);
    s
}

/// " of N generations or S env steps ...": the run's limits, for messages.
fn limits(cfg: &RunConfig) -> String {
    let r = &cfg.run;
    let mut s = String::new();
    for (limit, unit) in [
        (r.generations, "generations"),
        (r.max_env_steps, "env steps"),
        (r.max_train_env_steps, "training env steps"),
    ] {
        if let Some(n) = limit {
            let joint = if s.is_empty() { " of" } else { " or" };
            s += &format!("{joint} {n} {unit}");
        }
    }
    s
}

fn drive(exp: &mut Experiment, stop: &AtomicBool, quiet: bool) -> Result<()> {
    // A step budget is the bar's unit when there is one: generations then
    // vary in length and their number is not known in advance. With only a
    // training-step budget the bar counts training steps.
    let run = &exp.config().run;
    let train_only = run.max_env_steps.is_none() && run.max_train_env_steps.is_some();
    let budget = run.max_env_steps.or(run.max_train_env_steps);
    let target = run.generations;
    let (length, template) = match budget {
        Some(steps) if train_only => (
            steps,
            "{spinner} {human_pos}/{human_len} training steps [{bar:30}] {elapsed_precise} ETA {eta} {msg}",
        ),
        Some(steps) => (
            steps,
            "{spinner} {human_pos}/{human_len} steps [{bar:30}] {elapsed_precise} ETA {eta} {msg}",
        ),
        None => (
            target.unwrap_or(u64::MAX),
            "{spinner} gen {pos}/{len} [{bar:30}] {elapsed_precise} ETA {eta} {msg}",
        ),
    };
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        let b = ProgressBar::new(length);
        b.set_style(
            ProgressStyle::with_template(template)
                .expect("valid template")
                .progress_chars("=> "),
        );
        b
    };
    let position = |generation: u64, steps: u64| {
        if budget.is_some() {
            steps.min(length)
        } else {
            generation
        }
    };
    let progress = exp.progress();
    let mut train_steps = progress.train_env_steps;
    let steps_of = |total: u64, train: u64| if train_only { train } else { total };
    bar.set_position(position(
        exp.generation(),
        steps_of(progress.env_steps, train_steps),
    ));
    let print_lines = quiet || bar.is_hidden();
    let of = target.map_or(String::new(), |t| format!("/{t}"));
    let finished = exp.run(stop, |r| {
        train_steps += r.train_env_steps;
        bar.set_position(position(
            r.generation + 1,
            steps_of(r.total_env_steps, train_steps),
        ));
        let mut line = describe(r);
        if budget.is_some() {
            line = format!("gen {} | {line}", r.generation + 1);
        }
        bar.set_message(line);
        if print_lines {
            eprintln!(
                "gen {}{of}: {} | {} env steps",
                r.generation + 1,
                describe(r),
                r.total_env_steps
            );
        }
    })?;
    bar.finish();
    let dir = exp.run_dir().display().to_string();
    if finished {
        eprintln!("fgrl: done; run folder {dir} (evaluate with `fgrl eval {dir}`)");
        Ok(())
    } else {
        eprintln!(
            "fgrl: interrupted at generation {}; continue with `fgrl resume {dir}`",
            exp.generation()
        );
        std::process::exit(exit::INTERRUPTED);
    }
}
