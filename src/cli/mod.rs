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
    use tracing_subscriber::layer::SubscriberExt as _;
    use tracing_subscriber::util::SubscriberInitExt as _;
    use tracing_subscriber::{EnvFilter, Layer as _, reload};
    let filter = || {
        EnvFilter::try_new(console_spec(None))
            .unwrap_or_else(|_| EnvFilter::new("info,rustdds=off,ros2_client=warn"))
    };
    // Two filters of the same spec: `--log-level` sets both, `--disable-stdout-logs` only the
    // console's (rcl's), so /rosout gets the records stderr would.
    let (console, console_handle) = reload::Layer::new(filter());
    let (rosout, rosout_handle) = reload::Layer::new(filter());
    let ok = tracing_subscriber::registry()
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(crate::ros::logsafe::SafeStderrMaker)
                .with_target(false)
                .with_filter(console),
        )
        .with(crate::ros::rosout::RosoutLayer.with_filter(rosout))
        .try_init()
        .is_ok();
    if ok {
        let _ = CONSOLE_FILTER.set(Box::new(move |spec: &str| {
            if let Ok(f) = EnvFilter::try_new(spec) {
                let _ = console_handle.reload(f);
            }
        }));
        let _ = ROSOUT_FILTER.set(Box::new(move |spec: &str| {
            if let Ok(f) = EnvFilter::try_new(spec) {
                let _ = rosout_handle.reload(f);
            }
        }));
    }
}

/// Replaces the console filter with one of the given spec.
type Reload = Box<dyn Fn(&str) + Send + Sync>;

/// Replaces the console filter once `--ros-args` are read.
static CONSOLE_FILTER: std::sync::OnceLock<Reload> = std::sync::OnceLock::new();

/// Replaces the /rosout filter once `--ros-args` are read.
static ROSOUT_FILTER: std::sync::OnceLock<Reload> = std::sync::OnceLock::new();

/// The console filter: `level` (from `--log-level`) or RUST_LOG (default info) for sight;
/// rustdds, which reports routine discovery hiccups (peers without usable locators) as
/// warnings many a second, stays off unless RUST_LOG names it, and ros2-client, which logs
/// every parameter request at info (rclcpp does not), stays at warn unless RUST_LOG names it.
fn console_spec(level: Option<&str>) -> String {
    let env = std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into());
    let kept = |name: &str, default: &str| {
        let d: Vec<&str> = env
            .split(',')
            .filter(|d| d.trim().starts_with(name))
            .collect();
        if d.is_empty() {
            default.to_string()
        } else {
            d.join(",")
        }
    };
    let rustdds = kept("rustdds", "rustdds=off");
    let ros2_client = kept("ros2_client", "ros2_client=warn");
    match level {
        Some(l) => format!("{l},{rustdds},{ros2_client}"),
        None => {
            let mut spec = env.clone();
            if !env.contains("rustdds") {
                spec.push_str(",rustdds=off");
            }
            if !env.contains("ros2_client") {
                spec.push_str(",ros2_client=warn");
            }
            spec
        }
    }
}

/// Sets the console log level of sight's messages (`--log-level`; "off" for
/// `--disable-stdout-logs`), keeping RUST_LOG's rustdds directives.
pub fn set_console_log_level(level: &str) {
    if let Some(f) = CONSOLE_FILTER.get() {
        f(&console_spec(Some(level)));
    }
}

/// Sets the level of the records the node publishes on `/rosout` (`--log-level`).
pub fn set_rosout_log_level(level: &str) {
    if let Some(f) = ROSOUT_FILTER.get() {
        f(&console_spec(Some(level)));
    }
}
