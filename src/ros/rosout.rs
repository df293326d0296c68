//! The node's log records on `/rosout` (rcl_interfaces/msg/Log), as rcl publishes them: the
//! same records the node writes to stderr (the log level that filters one filters both), under
//! rcl's logger name (`arm1.anticipator` for `/arm1/anticipator`), on a reliable, transient-local
//! writer of depth 1000 with a 10 s lifespan (rcl `logging_rosout.h`,
//! `rcl_qos_profile_rosout_default`), so rqt_console and Foxglove's log panel started later still
//! get the last records.
//!
//! [`RosoutLayer`] is part of the process's tracing subscriber from the start; it forwards events
//! only while a node has [`start`]ed its publisher. Publishing happens on a thread of its own:
//! an event logged inside DDS (while a record is published) is not forwarded, so a record never
//! logs another, and a full queue drops records rather than blocking the thread that logs.

use ros2_client::builtin_interfaces::Time;
use ros2_client::log::Log;
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{Node, Publisher, QosProfile};
use std::cell::Cell;
use std::fmt::Write as _;
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Mutex, OnceLock};
use std::time::Duration;
use tracing::field::{Field, Visit};
use tracing_subscriber::layer::Context as LayerContext;

/// Records queued for publishing at most; more are dropped (and counted) until it drains.
const QUEUE: usize = 1000;

/// rcl's rosout QoS: reliable, transient local, keep last 1000, lifespan 10 s.
pub fn rosout_qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 1000 })
        .lifespan(Some(Duration::from_secs(10)))
}

/// rcl's logger name of the node `name` in `namespace`: the namespace's tokens and the name
/// joined by `.` (`rcl_node_get_logger_name`), e.g. `arm1.anticipator`; `sight_node` in `/`.
pub fn logger_name(namespace: &str, name: &str) -> String {
    namespace
        .split('/')
        .filter(|t| !t.is_empty())
        .chain(std::iter::once(name))
        .collect::<Vec<_>>()
        .join(".")
}

/// One record waiting to be published.
struct Record {
    level: u8,
    msg: String,
    file: String,
    function: String,
    line: u32,
}

/// Where the layer sends records while a node publishes them.
fn sink() -> &'static Mutex<Option<SyncSender<Record>>> {
    static SINK: OnceLock<Mutex<Option<SyncSender<Record>>>> = OnceLock::new();
    SINK.get_or_init(|| Mutex::new(None))
}

thread_local! {
    // Set on the publishing thread: what DDS logs while publishing a record is not forwarded.
    static PUBLISHING: Cell<bool> = const { Cell::new(false) };
}

/// The tracing layer that forwards the process's log events to `/rosout` while a node runs.
pub struct RosoutLayer;

/// The event's `message` and its other fields (`key=value`), as the stderr formatter shows them.
#[derive(Default)]
struct Text(String, String);

impl Visit for Text {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            let _ = write!(self.0, "{value:?}");
        } else {
            let _ = write!(self.1, " {}={value:?}", field.name());
        }
    }

    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            self.0.push_str(value);
        } else {
            let _ = write!(self.1, " {}={value}", field.name());
        }
    }
}

/// rcl_interfaces/msg/Log's level of a tracing level (TRACE is below DEBUG: reported as DEBUG).
pub fn level_of(l: &tracing::Level) -> u8 {
    match *l {
        tracing::Level::ERROR => Log::ERROR,
        tracing::Level::WARN => Log::WARN,
        tracing::Level::INFO => Log::INFO,
        _ => Log::DEBUG,
    }
}

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for RosoutLayer {
    fn on_event(&self, event: &tracing::Event<'_>, _ctx: LayerContext<'_, S>) {
        if PUBLISHING.with(Cell::get) {
            return;
        }
        let guard = sink().lock().unwrap_or_else(|e| e.into_inner());
        let Some(tx) = guard.as_ref() else { return };
        let meta = event.metadata();
        let mut text = Text::default();
        event.record(&mut text);
        let record = Record {
            level: level_of(meta.level()),
            msg: text.0 + &text.1,
            file: meta.file().unwrap_or("").to_string(),
            function: meta.module_path().unwrap_or("").to_string(),
            line: meta.line().unwrap_or(0),
        };
        match tx.try_send(record) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                DROPPED.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        }
    }
}

/// Records dropped because the queue was full.
static DROPPED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Why `/rosout` could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum RosoutError {
    /// The DDS writer could not be created.
    #[error("cannot create the /rosout publisher: {0}")]
    Publisher(String),
    /// The publishing thread could not be started.
    #[error("cannot start the /rosout thread: {0}")]
    Thread(String),
}

/// Publishes the process's log records on `/rosout` until dropped.
pub struct Rosout {
    thread: Option<std::thread::JoinHandle<()>>,
}

/// Starts publishing log records on `/rosout` for `node` (its logger name `logger`): creates the
/// node's rosout writer and connects [`RosoutLayer`] to it.
pub fn start(node: &mut Node, topic: &rustdds::Topic, logger: &str) -> Result<Rosout, RosoutError> {
    let publisher: Publisher<Log> = node
        .create_publisher(topic, Some(rosout_qos()))
        .map_err(|e| RosoutError::Publisher(format!("{e:?}")))?;
    let (tx, rx) = sync_channel(QUEUE);
    let name = logger.to_string();
    let thread = std::thread::Builder::new()
        .name("sight-rosout".into())
        .spawn(move || publish_all(&publisher, &rx, &name))
        .map_err(|e| RosoutError::Thread(e.to_string()))?;
    *sink().lock().unwrap_or_else(|e| e.into_inner()) = Some(tx);
    Ok(Rosout {
        thread: Some(thread),
    })
}

fn publish_all(publisher: &Publisher<Log>, rx: &Receiver<Record>, name: &str) {
    PUBLISHING.with(|p| p.set(true));
    let mut reported = 0;
    while let Ok(r) = rx.recv() {
        let dropped = DROPPED.load(std::sync::atomic::Ordering::Relaxed);
        let note = if dropped > reported {
            let n = dropped - reported;
            reported = dropped;
            format!(" ({n} earlier records were dropped: the /rosout queue was full)")
        } else {
            String::new()
        };
        let _ = publisher.publish(Log {
            stamp: Time::now(),
            level: r.level,
            name: name.to_string(),
            msg: r.msg + &note,
            file: r.file,
            function: r.function,
            line: r.line,
        });
    }
}

impl Drop for Rosout {
    fn drop(&mut self) {
        // Dropping the sender ends the thread once the queued records are out.
        sink().lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn logger_names_are_rcls() {
        assert_eq!(logger_name("/arm1", "anticipator"), "arm1.anticipator");
        assert_eq!(logger_name("/", "sight_node"), "sight_node");
        assert_eq!(logger_name("/a/b", "n"), "a.b.n");
    }
}
