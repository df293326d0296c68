//! The node's time, as rclcpp's `TimeSource` gives it: the system clock, or with the
//! `use_sim_time` parameter the newest `/clock` message (rosgraph_msgs/Clock, subscribed
//! best-effort with depth 1 as `rclcpp::ClockQoS`, absolute `/clock` whatever the namespace);
//! zero until the first `/clock` arrives, as ROS time is.

use super::types::Time;
use std::sync::{Arc, Mutex};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// The `/clock` topic (absolute: rclcpp does not namespace it).
pub const CLOCK_TOPIC: &str = "/clock";

/// The node's clock; clones share the same `/clock` time.
#[derive(Clone, Debug)]
pub struct NodeClock {
    sim: Option<Arc<Mutex<Option<Time>>>>,
    start: Instant,
}

impl NodeClock {
    /// The system clock (`use_sim_time` false).
    pub fn system() -> NodeClock {
        NodeClock {
            sim: None,
            start: Instant::now(),
        }
    }

    /// A clock that follows `/clock` (`use_sim_time` true), zero until [`NodeClock::set`].
    pub fn sim() -> NodeClock {
        NodeClock {
            sim: Some(Arc::new(Mutex::new(None))),
            start: Instant::now(),
        }
    }

    /// [`NodeClock::sim`] when `use_sim_time`, else [`NodeClock::system`].
    pub fn new(use_sim_time: bool) -> NodeClock {
        if use_sim_time {
            NodeClock::sim()
        } else {
            NodeClock::system()
        }
    }

    /// Whether the clock follows `/clock`.
    pub fn is_sim(&self) -> bool {
        self.sim.is_some()
    }

    /// Takes a `/clock` message's time (ignored by a system clock).
    pub fn set(&self, t: Time) {
        if let Some(s) = &self.sim {
            *s.lock().unwrap_or_else(|e| e.into_inner()) = Some(t);
        }
    }

    /// Whether a `/clock` message has arrived (always true for the system clock).
    pub fn started(&self) -> bool {
        match &self.sim {
            Some(s) => s.lock().unwrap_or_else(|e| e.into_inner()).is_some(),
            None => true,
        }
    }

    /// The current time: `/clock`'s (zero before the first message) or the system's.
    pub fn now(&self) -> Time {
        match &self.sim {
            Some(s) => s
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .clone()
                .unwrap_or_default(),
            None => {
                let d = SystemTime::now()
                    .duration_since(UNIX_EPOCH)
                    .unwrap_or_default();
                Time {
                    sec: d.as_secs().min(i32::MAX as u64) as i32,
                    nanosec: d.subsec_nanos(),
                }
            }
        }
    }

    /// Seconds for measuring ages (how old a hint is): `/clock`'s time with sim time, else a
    /// steady clock (immune to system clock steps) counted from the clock's creation.
    pub fn age_secs(&self) -> f64 {
        match &self.sim {
            Some(_) => {
                let t = self.now();
                t.sec as f64 + t.nanosec as f64 * 1e-9
            }
            None => self.start.elapsed().as_secs_f64(),
        }
    }
}

/// Best-effort, volatile, keep last 1: `rclcpp::ClockQoS` (matches reliable and best-effort
/// `/clock` publishers, e.g. `ros2 bag play --clock` and simulators).
pub fn clock_qos() -> ros2_client::QosProfile {
    use ros2_client::qos::{Durability, History};
    ros2_client::QosProfile::subscription_default()
        .reliability_best_effort()
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 1 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_time_is_zero_until_clock_then_follows_it() {
        let c = NodeClock::sim();
        assert!(!c.started());
        assert_eq!(c.now(), Time::default());
        let shared = c.clone();
        shared.set(Time {
            sec: 100,
            nanosec: 500_000_000,
        });
        assert!(c.started());
        assert_eq!(c.age_secs(), 100.5);
        let s = NodeClock::system();
        assert!(s.now().sec > 1_600_000_000);
        s.set(Time::default());
        assert!(s.now().sec > 1_600_000_000, "a system clock ignores /clock");
    }
}
