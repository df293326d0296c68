//! The QoS a topic's writers offered, as rosbag2 records it (`offered_qos_profiles`): written in
//! metadata format 9 (Jazzy: a list of profiles with the policies by name) and read back from
//! formats 4 to 9 (before 9 a YAML text inside a string, policies as rmw's enum numbers).
//!
//! `ros2 bag play` offers what a topic's profiles agree on, so a bag that records the real
//! offer replays with it (a transient-local answer stays latched, a best-effort image stays
//! best effort); an empty list makes it fall back to reliable, volatile.

use ros2_client::QosProfile;
use ros2_client::qos::{Durability, History, Liveliness, Reliability};
use serde::Serialize;

/// rmw's `RMW_DURATION_INFINITE` as rosbag2 writes it (what the RMWs report for DDS's infinite
/// deadline, lifespan and lease duration).
pub const INFINITE: QosTime = QosTime {
    sec: 9_223_372_036,
    nsec: 854_775_807,
};

/// A duration of a QoS policy: seconds and nanoseconds, as rmw_time_t.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct QosTime {
    /// Whole seconds.
    pub sec: u64,
    /// Nanoseconds past them.
    pub nsec: u64,
}

/// One offered profile, with every policy rosbag2 records; the policy values are rmw's names
/// (`keep_last`, `reliable`, `transient_local`, `automatic`, ..., `unknown`).
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct RecordedQos {
    /// `system_default`, `keep_last`, `keep_all` or `unknown`.
    pub history: &'static str,
    /// History depth (0 when not keep_last).
    pub depth: u64,
    /// `system_default`, `reliable`, `best_effort`, `unknown` or `best_available`.
    pub reliability: &'static str,
    /// `system_default`, `transient_local`, `volatile`, `unknown` or `best_available`.
    pub durability: &'static str,
    /// Deadline period.
    pub deadline: QosTime,
    /// Lifespan of a sample.
    pub lifespan: QosTime,
    /// `system_default`, `automatic`, `manual_by_node`, `manual_by_topic`, `unknown` or
    /// `best_available`.
    pub liveliness: &'static str,
    /// Liveliness lease duration.
    pub liveliness_lease_duration: QosTime,
    /// rmw's flag for topics named outside the ROS conventions (false for ROS topics).
    pub avoid_ros_namespace_conventions: bool,
}

// rmw's enum orders (rmw/types.h), which formats before 9 write as numbers.
const HISTORY: [&str; 4] = ["system_default", "keep_last", "keep_all", "unknown"];
const RELIABILITY: [&str; 5] = [
    "system_default",
    "reliable",
    "best_effort",
    "unknown",
    "best_available",
];
const DURABILITY: [&str; 5] = [
    "system_default",
    "transient_local",
    "volatile",
    "unknown",
    "best_available",
];
const LIVELINESS: [&str; 6] = [
    "system_default",
    "automatic",
    "manual_by_node",
    "manual_by_topic",
    "unknown",
    "best_available",
];

/// A duration as rmw reports it: infinite (`None`, as ros2-client writes DDS's infinite) is
/// `RMW_DURATION_INFINITE`.
fn time(d: Option<std::time::Duration>) -> QosTime {
    match d {
        None => INFINITE,
        Some(d) => QosTime {
            sec: d.as_secs(),
            nsec: u64::from(d.subsec_nanos()),
        },
    }
}

impl RecordedQos {
    /// The profile a writer with QoS `q` offers, as rmw_fastrtps and rmw_cyclonedds report it
    /// in discovery (infinite durations as `RMW_DURATION_INFINITE`).
    pub fn from_profile(q: &QosProfile) -> RecordedQos {
        let (history, depth) = match q.history {
            History::KeepAll => ("keep_all", 0),
            History::KeepLast { depth } => ("keep_last", depth as u64),
        };
        RecordedQos {
            history,
            depth,
            reliability: match q.reliability {
                Reliability::BestEffort => "best_effort",
                Reliability::Reliable { .. } => "reliable",
            },
            durability: match q.durability {
                Durability::TransientLocal => "transient_local",
                Durability::Volatile => "volatile",
            },
            deadline: time(q.deadline),
            lifespan: time(q.lifespan),
            liveliness: match q.liveliness {
                Liveliness::Automatic => "automatic",
                Liveliness::ManualByTopic => "manual_by_topic",
            },
            liveliness_lease_duration: time(q.liveliness_lease),
            avoid_ros_namespace_conventions: false,
        }
    }
}

/// The profiles as YAML text, the v9 layout: the `offered_qos_profiles` of an MCAP channel's
/// metadata (rosbag2's `serialize_rclcpp_qos_vector`).
pub fn to_yaml(profiles: &[RecordedQos]) -> String {
    if profiles.is_empty() {
        return String::new();
    }
    serde_yaml::to_string(profiles)
        .map(|s| s.trim_end().to_string())
        .unwrap_or_default()
}

/// Reads `offered_qos_profiles` as any rosbag2 format from 4 to 9 writes it: a YAML list (9),
/// or a string holding one (4 to 8; policies as names or rmw's numbers, both auto-detected as
/// rosbag2 does). Empty (`''`, `[]`, absent): no profiles.
pub fn parse(v: &serde_yaml::Value) -> Result<Vec<RecordedQos>, String> {
    use serde_yaml::Value;
    let list = match v {
        Value::Null => return Ok(Vec::new()),
        Value::String(s) if s.trim().is_empty() => return Ok(Vec::new()),
        Value::String(s) => {
            serde_yaml::from_str::<Value>(s).map_err(|e| format!("not YAML: {e}"))?
        }
        other => other.clone(),
    };
    let Value::Sequence(items) = list else {
        return Err("not a list of QoS profiles".into());
    };
    items
        .iter()
        .enumerate()
        .map(|(i, p)| profile(p).map_err(|e| format!("profile {}: {e}", i + 1)))
        .collect()
}

fn profile(p: &serde_yaml::Value) -> Result<RecordedQos, String> {
    let field = |k: &str| p.get(k).ok_or_else(|| format!("no '{k}'"));
    let named = |k: &str, names: &[&'static str]| -> Result<&'static str, String> {
        let v = field(k)?;
        if let Some(n) = v.as_u64() {
            return names
                .get(n as usize)
                .copied()
                .ok_or_else(|| format!("'{k}' {n} is not one of rmw's values"));
        }
        let s = v.as_str().ok_or_else(|| format!("'{k}' is not a name"))?;
        names
            .iter()
            .find(|x| x.eq_ignore_ascii_case(s))
            .copied()
            .ok_or_else(|| format!("'{k}' '{s}' is not one of {}", names.join(", ")))
    };
    let t = |k: &str| -> Result<QosTime, String> {
        let v = field(k)?;
        let part = |n: &str| {
            v.get(n)
                .and_then(|x| x.as_u64())
                .ok_or_else(|| format!("'{k}' has no whole '{n}'"))
        };
        Ok(QosTime {
            sec: part("sec")?,
            nsec: part("nsec")?,
        })
    };
    Ok(RecordedQos {
        history: named("history", &HISTORY)?,
        depth: field("depth")?
            .as_u64()
            .ok_or("'depth' is not a whole number")?,
        reliability: named("reliability", &RELIABILITY)?,
        durability: named("durability", &DURABILITY)?,
        deadline: t("deadline")?,
        lifespan: t("lifespan")?,
        liveliness: named("liveliness", &LIVELINESS)?,
        liveliness_lease_duration: t("liveliness_lease_duration")?,
        avoid_ros_namespace_conventions: p
            .get("avoid_ros_namespace_conventions")
            .and_then(|x| x.as_bool())
            .unwrap_or(false),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transient_local_answer_profile() {
        let q = QosProfile::publisher_default()
            .durability(Durability::TransientLocal)
            .history(History::KeepLast { depth: 1 });
        let r = RecordedQos::from_profile(&q);
        assert_eq!(
            (
                r.history,
                r.depth,
                r.reliability,
                r.durability,
                r.liveliness
            ),
            ("keep_last", 1, "reliable", "transient_local", "automatic")
        );
        assert_eq!(r.deadline, INFINITE);
        // Round trip through both layouts.
        let text = to_yaml(std::slice::from_ref(&r));
        assert_eq!(
            parse(&serde_yaml::Value::String(text.clone())),
            Ok(vec![r.clone()])
        );
        let list: serde_yaml::Value = serde_yaml::from_str(&text).unwrap();
        assert_eq!(parse(&list), Ok(vec![r]));
    }

    #[test]
    fn reads_format_8_numbers() {
        // As rosbag2's own test bags (ros2bag/test/resources/empty_bag) write them.
        let v8 = "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 0\n    nsec: 0\n  lifespan:\n    sec: 10\n    nsec: 0\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n  avoid_ros_namespace_conventions: false";
        let p = parse(&serde_yaml::Value::String(v8.into())).unwrap();
        assert_eq!(
            (
                p[0].history,
                p[0].reliability,
                p[0].durability,
                p[0].lifespan.sec
            ),
            ("unknown", "reliable", "volatile", 10)
        );
        assert!(parse(&serde_yaml::Value::String("- history: 9".into())).is_err());
        assert_eq!(parse(&serde_yaml::Value::String(String::new())), Ok(vec![]));
    }
}
