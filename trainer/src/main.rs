//! The `strider` command line: simulate, benchmark, train, evaluate, export, adapt and run
//! GNN-embedding policies — in the simulator, hardware-in-the-loop over the bus, or on the
//! firmware under QEMU — and the paper's experiments. Every subcommand is documented in
//! `--help` and in `docs/cli.md`; `--json` outputs are part of the interface. The work is
//! done by the `strider` library; each subcommand is a file of [`cmd`].

mod cmd;

use clap::{Parser, Subcommand};

/// A thread-friendly allocator: the simulator allocates per step inside rapier, and glibc's
/// malloc made two rollout threads contend.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
use std::process::ExitCode;

/// strider: structure-aware unified robot policies that run on microcontrollers.
#[derive(Parser)]
#[command(name = "strider", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The simulator: import models, reference rollouts, robot families, tasks.
    Sim {
        #[command(subcommand)]
        command: cmd::sim::SimCommand,
    },
    /// Benchmarks that print speed against a comparator measured in the same run.
    Bench {
        #[command(subcommand)]
        command: cmd::bench::BenchCommand,
    },
    /// Train a policy with PPO over a set of tasks (the paper's Algorithm 1).
    Train(cmd::train::TrainArgs),
    /// Evaluate a policy blob with the runtime's forward pass in the simulator, per task.
    Eval(cmd::eval::EvalArgs),
    /// The paper's experiments: Table I and the learning curves, Table II (resumable).
    Experiment {
        #[command(subcommand)]
        command: cmd::experiment::ExperimentCommand,
    },
    /// Few-shot adaptation to a new robot: a new embedding row learns, and with `--learn` the
    /// policy head or every weight too.
    Adapt(cmd::adapt::AdaptArgs),
    /// Export a run's checkpoint into a policy blob.
    Export(cmd::export::ExportArgs),
    /// Pick a run's best snapshot on its own tasks (episodes apart from the reported ones)
    /// into RUN/selected.blob.
    Select(cmd::select::SelectArgs),
    /// Fit a ground estimator to a policy blob, so that its controller can pick the ground
    /// embedding itself from the recent sensor history.
    Estimator(cmd::estimator::EstimatorArgs),
    /// Show what a policy blob holds, its sizes and RAM needs, and whether it is intact.
    Inspect(cmd::inspect::InspectArgs),
    /// Hardware in the loop: the simulator as the robot on the bus, the runtime as the
    /// controller (in process, over TCP, or as firmware under QEMU).
    Hil(cmd::hil::HilArgs),
    /// Host the runtime as a controller on a TCP port at the blob's control rate.
    Controller(cmd::controller::ControllerArgs),
    /// Draw a policy's episode: links, joints, ground per segment, time (`.gif` or `.svg`).
    Render(cmd::render::RenderArgs),
    /// The tour: train the compact GNN-embedding on four robot × ground combinations (3M env
    /// steps, minutes), export it, run it hardware-in-the-loop and render an episode.
    Demo(cmd::demo::DemoArgs),
}

fn main() -> ExitCode {
    restore_sigpipe();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Sim { command } => cmd::sim::run(command),
        Command::Bench { command } => cmd::bench::run(command),
        Command::Demo(args) => cmd::demo::run(args),
        Command::Inspect(args) => cmd::inspect::run(args),
        Command::Train(args) => cmd::train::run(args),
        Command::Eval(args) => cmd::eval::run(args),
        Command::Adapt(args) => cmd::adapt::run(args),
        Command::Experiment { command } => cmd::experiment::run(command),
        Command::Export(args) => cmd::export::run(args),
        Command::Select(args) => cmd::select::run(args),
        Command::Estimator(args) => cmd::estimator::run(args),
        Command::Hil(args) => cmd::hil::run(args),
        Command::Render(args) => cmd::render::run(args),
        Command::Controller(args) => cmd::controller::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.downcast_ref::<strider::train::Interrupted>().is_some() => {
            // The shell's convention for a process stopped by SIGINT.
            eprintln!("{e:#}");
            ExitCode::from(130)
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Rust starts a program with SIGPIPE ignored, so a closed stdout (`strider … | head`) makes
/// the next `println!` panic. A command-line tool ends quietly instead, as `cat` does. Sockets
/// are unaffected: the standard library sends with `MSG_NOSIGNAL`, so a dropped TCP peer is
/// still an error the controller handles.
#[cfg(unix)]
fn restore_sigpipe() {
    // SAFETY: called first in `main`, before any thread exists; SIG_DFL is a valid handler.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

#[cfg(not(unix))]
fn restore_sigpipe() {}
