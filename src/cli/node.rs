//! `sight node`, `sight replay` and `sight bag`: the ROS 2 side of the command line.

use crate::bag::replay::{ReplaySummary, ReplayTopics, replay};
use crate::ros::params::{Resolved, resolve};
use crate::ros::pipeline::Pipeline;
use anyhow::Result;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// Parameter options shared by `sight node` and `sight replay`.
#[derive(clap::Args, Debug, Clone)]
pub struct ParamArgs {
    /// A ROS 2 params YAML (`sight_node: ros__parameters: ...`); see config/sight_node.yaml.
    #[arg(long)]
    pub params_file: Option<PathBuf>,
    /// ROS arguments, as rcl reads them (everything after it): `-p [NODE:]NAME:=VALUE`,
    /// `-r FROM:=TO`, `-r __node:=NAME`, `-r __ns:=/NS`, `--params-file F`, `--log-level
    /// [LOGGER:=]LEVEL`, `-e/--enclave E`, `--enable/--disable-stdout-logs`, `--enable/--disable-rosout-logs`.
    #[arg(long = "ros-args", num_args = 0.., allow_hyphen_values = true)]
    pub ros_args: Option<Vec<String>>,
    /// MANO directory (MANO_RIGHT.pkl, MANO_LEFT.pkl) or one model file: sets the 'mano' parameter.
    #[arg(long)]
    pub mano: Option<PathBuf>,
}

impl ParamArgs {
    /// The resolved parameters; `--log-level` and `--disable-stdout-logs` take effect here.
    pub fn resolve(&self) -> Result<Resolved> {
        let mut r = resolve(
            self.params_file.as_deref(),
            self.ros_args.as_deref().unwrap_or(&[]),
        )?;
        if let Some(m) = &self.mano {
            r.params.mano = m.display().to_string();
        }
        if !r.stdout_logs {
            super::set_console_log_level("off");
        } else if let Some(l) = r.log_level() {
            super::set_console_log_level(l.filter());
        }
        if let Some(l) = r.log_level() {
            super::set_rosout_log_level(l.filter());
        }
        Ok(r)
    }
}

/// Arguments of `sight node`.
#[derive(clap::Args, Debug)]
pub struct NodeArgs {
    /// Parameters.
    #[command(flatten)]
    pub params: ParamArgs,
}

/// Runs `sight node` until SIGINT or SIGTERM, then leaves the graph and returns (exit 0).
pub fn run_node(a: &NodeArgs) -> Result<()> {
    let r = a.params.resolve()?;
    let stop = Arc::new(AtomicBool::new(false));
    // Installed as handlers, so they also override a SIGINT a script's `&` made ignored. A
    // second signal while stopping ends the process at once (exit 1).
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register_conditional_shutdown(sig, 1, stop.clone())
            .and_then(|_| signal_hook::flag::register(sig, stop.clone()))
            .map_err(|e| anyhow::anyhow!("cannot handle signal {sig}: {e}"))?;
    }
    crate::ros::node::run(&r, stop, None)?;
    tracing::info!("{} stopped", r.names.fqn());
    Ok(())
}

/// Arguments of `sight replay`.
#[derive(clap::Args, Debug)]
pub struct ReplayArgs {
    /// Input bag: a rosbag2 directory (MCAP or sqlite3), or one .mcap / .db3 file.
    pub bag: PathBuf,
    /// Output bag directory (MCAP).
    #[arg(long)]
    pub out: PathBuf,
    /// Image topic (default: the first sensor_msgs/Image or CompressedImage topic).
    #[arg(long)]
    pub image_topic: Option<String>,
    /// Task topic (default: the first std_msgs/String topic).
    #[arg(long)]
    pub task_topic: Option<String>,
    /// Answer every N-th image.
    #[arg(long, default_value_t = 1)]
    pub every: usize,
    /// Parameters (checkpoint, database, sampler, output topics ...).
    #[command(flatten)]
    pub params: ParamArgs,
}

/// Prints a replay's summary.
pub fn print_summary(s: &ReplaySummary, out: &std::path::Path) {
    let mut l = s.latencies.clone();
    l.sort_by(f64::total_cmp);
    let median = l.get(l.len() / 2).copied().unwrap_or(0.0);
    println!(
        "{} images: {} answered, {} skipped, {} failed; median latency {median:.2} s; wrote {}",
        s.images,
        s.answered,
        s.skipped,
        s.failures.len(),
        out.display()
    );
    for f in &s.failures {
        println!("  failed: {f}");
    }
}

/// Runs `sight replay`.
pub fn run_replay(a: &ReplayArgs) -> Result<()> {
    crate::bag::check_output_apart(&a.bag, &a.out)?;
    let r = a.params.resolve()?;
    let bag = crate::bag::read(&a.bag)?;
    let pipeline = Pipeline::load(&r.params)?;
    let topics = ReplayTopics {
        image: a.image_topic.clone(),
        task: a.task_topic.clone(),
        ..Default::default()
    };
    let s = replay(
        &bag,
        &pipeline,
        &topics,
        a.every,
        &a.out,
        &r.topic(&r.params.trajectories_topic),
        &r.topic(&r.params.markers_topic),
    )?;
    print_summary(&s, &a.out);
    if s.answered == 0 {
        anyhow::bail!("no image of {} was answered", a.bag.display());
    }
    Ok(())
}

/// `sight bag ...`.
#[derive(clap::Subcommand, Debug)]
pub enum BagCommand {
    /// List a bag's storage, topics, types and message counts.
    Info {
        /// The bag.
        bag: PathBuf,
    },
    /// Copy every intact message of a damaged or truncated MCAP bag into a new bag and report
    /// what was lost (damaged byte ranges, messages per topic), as `ros2 bag reindex` rebuilds one.
    Recover {
        /// The damaged bag: a rosbag2 directory or one .mcap file.
        bag: PathBuf,
        /// Output bag directory (MCAP), outside the input.
        out: PathBuf,
    },
    /// Record a bag from a synthetic dataset's test split (tasks, detections, wrist poses, images).
    RecordSynth {
        /// Dataset directory.
        #[arg(long)]
        data: PathBuf,
        /// Output bag directory.
        #[arg(long)]
        out: PathBuf,
        /// Sequences to record.
        #[arg(long, default_value_t = 10)]
        count: usize,
    },
}

/// Runs `sight bag`.
pub fn run_bag(c: &BagCommand) -> Result<()> {
    match c {
        BagCommand::Info { bag } => {
            let b = crate::bag::read(bag)?;
            println!(
                "storage {}; {} messages in {} file(s)",
                b.storage,
                b.messages.len(),
                b.files.len()
            );
            for t in &b.topics {
                println!("  {:<32} {:<40} {}", t.name, t.ty, t.count);
            }
            Ok(())
        }
        BagCommand::Recover { bag, out } => {
            let r = crate::bag::recover::recover(bag, out)?;
            crate::bag::recover::print_report(&r);
            Ok(())
        }
        BagCommand::RecordSynth { data, out, count } => {
            let ds = crate::data::format::Dataset::open(data)?;
            let tasks = crate::bag::demo::record_synth(&ds, *count, out)?;
            println!(
                "recorded {} sequences ({}) to {}",
                tasks.len(),
                tasks.join(", "),
                out.display()
            );
            Ok(())
        }
    }
}
