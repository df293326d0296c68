//! The `sight` command line: one subcommand per job, each in its own file.

pub mod bench;
mod bench_peer;
mod convert;
mod data;
mod db;
mod demo;
mod eval;
mod hand;
mod node;
mod sample;
mod security;
mod synth;
mod train;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Anticipates how a hand and the object it holds will move, from one image and a short task.
#[derive(Parser, Debug)]
#[command(name = "sight", version, about, long_about = None)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Subcommand, Debug)]
// Parsed once per process: boxing the large argument structs would buy nothing.
#[allow(clippy::large_enum_variant)]
pub enum Command {
    /// Pose a hand model (built-in or MANO) and write its mesh and joints, to check a MANO setup.
    Hand(hand::HandArgs),
    /// Inspect a dataset: check every file, preview a sequence.
    #[command(subcommand)]
    Data(data::DataCommand),
    /// Convert a released dataset (HOI4D, H2O) into the dataset format.
    #[command(subcommand)]
    Convert(convert::ConvertCommand),
    /// Generate a synthetic hand-object dataset (objects, task motions, images) in the dataset format.
    Synth(synth::SynthArgs),
    /// Train a model on a dataset.
    Train(train::TrainArgs),
    /// Generate hand-object trajectories for one image and task.
    Sample(sample::SampleArgs),
    /// Build or query the mesh retrieval database.
    #[command(subcommand)]
    Db(db::DbCommand),
    /// Evaluate a checkpoint on a dataset: the full suite and report, or one subcommand.
    Eval(eval::EvalArgs),
    /// Run the ROS 2 node.
    Node(node::NodeArgs),
    /// Run the node's pipeline over a bag's images into an output MCAP bag.
    Replay(node::ReplayArgs),
    /// Inspect or record bags.
    #[command(subcommand)]
    Bag(node::BagCommand),
    /// Replay the demo recording through the pipeline with the embedded default model.
    Demo(demo::DemoArgs),
    /// Latency figures of the pipeline on this machine (samplers, guidance, parts).
    Bench(bench::BenchArgs),
    /// Make SROS2 keystores and enclaves (the layout `ros2 security` makes).
    #[command(subcommand)]
    Security(security::SecurityCommand),
}

/// Runs the command line and maps errors to exit code 1 with a one-paragraph message.
pub fn main() -> ExitCode {
    init_logging();
    let cli = Cli::parse();
    if matches!(
        cli.command,
        Command::Node(_)
            | Command::Replay(_)
            | Command::Demo(_)
            | Command::Sample(_)
            | Command::Bench(_)
    ) {
        crate::util::one_pool_thread_for_requests();
    }
    let result = match cli.command {
        Command::Hand(a) => hand::run(&a),
        Command::Synth(a) => synth::run(&a),
        Command::Data(c) => data::run(&c),
        Command::Convert(c) => convert::run(&c),
        Command::Train(a) => train::run(&a),
        Command::Sample(a) => sample::run(&a),
        Command::Eval(c) => eval::run(&c),
        Command::Db(c) => db::run(&c),
        Command::Node(a) => node::run_node(&a),
        Command::Replay(a) => node::run_replay(&a),
        Command::Bag(c) => node::run_bag(&c),
        Command::Demo(a) => demo::run(&a),
        Command::Bench(a) => bench::run(&a),
        Command::Security(c) => security::run(&c),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Logs to stderr, filtered by RUST_LOG (default: info), with control characters escaped.
fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_new(console_spec(None))
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,rustdds=off"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(crate::ros::logsafe::SafeStderrMaker)
        .with_target(false)
        .with_filter_reloading();
    let handle = builder.reload_handle();
    if builder.try_init().is_ok() {
        let _ = CONSOLE_FILTER.set(Box::new(move |spec: &str| {
            if let Ok(f) = tracing_subscriber::EnvFilter::try_new(spec) {
                let _ = handle.reload(f);
            }
        }));
    }
}

/// Replaces the console filter with one of the given spec.
type Reload = Box<dyn Fn(&str) + Send + Sync>;

/// Replaces the console filter once `--ros-args` are read.
static CONSOLE_FILTER: std::sync::OnceLock<Reload> = std::sync::OnceLock::new();

/// The console filter: `level` (from `--log-level`) or RUST_LOG (default info) for sight;
/// rustdds, which reports routine discovery hiccups (peers without usable locators) as
/// warnings many a second, stays off unless RUST_LOG names it.
fn console_spec(level: Option<&str>) -> String {
    let env = std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into());
    let rustdds: Vec<&str> = env
        .split(',')
        .filter(|d| d.trim().starts_with("rustdds"))
        .collect();
    let rustdds = if rustdds.is_empty() {
        "rustdds=off".to_string()
    } else {
        rustdds.join(",")
    };
    match level {
        Some(l) => format!("{l},{rustdds}"),
        None if env.contains("rustdds") => env,
        None => format!("{env},rustdds=off"),
    }
}

/// Sets the console log level of sight's messages (`--log-level`; "off" for
/// `--disable-stdout-logs`), keeping RUST_LOG's rustdds directives.
pub fn set_console_log_level(level: &str) {
    if let Some(f) = CONSOLE_FILTER.get() {
        f(&console_spec(Some(level)));
    }
}
