//! `sight demo`: the README's main job. Replays bags/demo through the pipeline with the embedded
//! default model into an output bag and a preview PNG, or (`--live`) publishes the recording on
//! DDS to a node running in the same process and prints what comes back over DDS.

use super::node::{ParamArgs, print_summary};
use crate::bag::replay::{ReplayTopics, replay};
use crate::bag::{BagMessage, decode};
use crate::render::overlay::{Anchor, View};
use crate::ros::node::{advertise, context, reliable_qos, sensor_qos, subscribe};
use crate::ros::pipeline::Pipeline;
use crate::ros::types::*;
use anyhow::{Result, anyhow, bail};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Arguments of `sight demo`.
#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// The recording to replay.
    #[arg(long, default_value = "bags/demo")]
    pub bag: PathBuf,
    /// Output directory: the output bag (out/bag) and the preview (out/preview.png).
    #[arg(long, default_value = "target/sight-demo")]
    pub out: PathBuf,
    /// Publish the recording on DDS to a node in this process instead of replaying offline.
    #[arg(long)]
    pub live: bool,
    /// Camera intrinsics "FX,FY,CX,CY" (pixels) of the recording's images, for the preview (the node
    /// does not read sensor_msgs/CameraInfo; default: a 60 degree field of view, said so in the
    /// caption).
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// Depth (metres along the optical axis) at which the preview puts an unanchored answer's
    /// wrist (answers a wrist pose anchors need none).
    #[arg(long, default_value_t = crate::render::overlay::DEFAULT_WRIST_DEPTH)]
    pub wrist_depth: f64,
    /// Parameters (the defaults use models/default and its database).
    #[command(flatten)]
    pub params: ParamArgs,
}

/// One line per answer: what came back.
fn describe(t: &HoiTrajectories) -> String {
    let Some(s) = t.samples.first() else {
        return format!("'{}': no samples", t.task);
    };
    // The task statistics of the evaluation, on the object poses the message carries.
    let part = |poses: &[Pose]| {
        poses
            .iter()
            .map(nalgebra::Isometry3::from)
            .collect::<Vec<_>>()
    };
    let mut parts = vec![part(&s.object.base)];
    if !s.object.moving.is_empty() {
        parts.push(part(&s.object.moving));
    }
    let articulated = parts.len() > 1;
    let st = match s.object.base.is_empty() {
        true => crate::eval::tasks::TaskStats::default(),
        false => crate::eval::tasks::stats(&crate::motion::Motion {
            fps: 0.0,
            hands: vec![],
            object: Some(crate::motion::ObjectTrack { parts }),
        }),
    };
    let (tilt, travel) = (st.tilt_deg, st.travel_cm / 100.0);
    let hinge = if articulated {
        format!(", hinge sweeps {:.0} deg", st.hinge_deg)
    } else {
        String::new()
    };
    let mesh = if s.object.mesh_id.is_empty() {
        "no mesh".to_string()
    } else {
        format!(
            "{} ({}, score {:.2})",
            s.object.mesh_id, s.object.category, s.object.retrieval_score
        )
    };
    format!(
        "'{}': {} frames in {}; object tilts {tilt:.0} deg, travels {:.1} cm{hinge}; mesh {mesh}; penetration {:.1} mm; {:.2} s",
        t.task,
        t.frames,
        t.header.frame_id,
        travel * 100.0,
        s.max_penetration * 1000.0,
        t.info.latency
    )
}

/// Runs `sight demo`.
pub fn run(a: &DemoArgs) -> Result<()> {
    if !a.bag.exists() {
        bail!(
            "no recording at {} (run from the repository root, or pass --bag)",
            a.bag.display()
        );
    }
    if !a.live {
        crate::bag::check_output_apart(&a.bag, &a.out.join("bag"))?;
    }
    let r = a.params.resolve()?;
    let bag = crate::bag::read(&a.bag)?;
    if a.live {
        return live(&r, &bag);
    }
    let pipeline = Pipeline::load(&r.params)?;
    let out_bag = a.out.join("bag");
    let s = replay(
        &bag,
        &pipeline,
        &ReplayTopics::default(),
        1,
        &out_bag,
        &r.topic(&r.params.trajectories_topic),
        &r.topic(&r.params.markers_topic),
    )?;
    let preview = a.out.join("preview.png");
    if let (Some(first), Some(input)) = (&s.first, &s.first_input) {
        println!("{}", describe(&first.trajectories));
        let (right, left) = (&pipeline.hands().right, &pipeline.hands().left);
        let given = a
            .intrinsics
            .as_deref()
            .map(crate::render::overlay::parse_intrinsics)
            .transpose()?;
        let img = &input.image;
        let anchor = if first.trajectories.info.anchor == "camera" {
            Anchor::Camera
        } else {
            Anchor::WristOrigin {
                wrist_px: input
                    .wrist_px
                    .unwrap_or_else(|| crate::vision::image_centre(img)),
                depth: a.wrist_depth,
            }
        };
        let view = View::new(img.width(), img.height(), given, anchor)?.legible();
        let motion = &first.motions[0];
        let panel =
            crate::render::overlay::overlay(img, motion, &first.mesh, &view, None, right, left)?;
        // The frames from the same camera, the answer placed as in the overlay.
        let mut placed = motion.clone();
        placed.translate(&view.origin());
        let all = crate::render::preview::beside_overlay(
            &panel,
            &placed,
            &first.mesh,
            view.intrinsics,
            right,
            left,
        )?;
        crate::util::write_png(&preview, &all)?;
    }
    let out = crate::bag::read(&out_bag)?;
    for m in out
        .messages
        .iter()
        .filter(|m| m.ty == "sight_msgs/msg/HoiTrajectories")
        .skip(1)
    {
        println!(
            "{}",
            describe(&decode::<HoiTrajectories>(&m.data, &m.topic)?)
        );
    }
    print_summary(&s, &out_bag);
    println!("preview: {}", preview.display());
    if s.answered == 0 {
        bail!("the demo answered no image");
    }
    Ok(())
}

fn typed<T: serde::de::DeserializeOwned>(m: &BagMessage) -> Result<T> {
    decode(&m.data, &format!("{} at {} ns", m.topic, m.log_time))
}

/// Live mode: a node thread and a player on the same DDS domain.
fn live(r: &crate::ros::params::Resolved, bag: &crate::bag::Bag) -> Result<()> {
    let p = r.params.clone();
    let stop = Arc::new(AtomicBool::new(false));
    let node_thread = {
        let (r, stop) = (r.clone(), stop.clone());
        std::thread::spawn(move || crate::ros::node::run(&r, stop, None))
    };
    let ctx = context(p.domain_id, p.loopback_only)?;
    let mut player = ctx
        .new_node(
            ros2_client::NodeName::new("/", "sight_demo_player").map_err(|e| anyhow!("{e:?}"))?,
            ros2_client::NodeOptions::new().enable_rosout(false),
        )
        .map_err(|e| anyhow!("cannot create the player node: {e:?}"))?;
    let img_pub = advertise::<Image>(&mut player, &r.topic(&p.image_topic), sensor_qos())?;
    let task_pub = advertise::<StringMsg>(&mut player, &r.topic(&p.task_topic), reliable_qos())?;
    let det_pub =
        advertise::<Detection2DArray>(&mut player, &r.topic(&p.detections_topic), reliable_qos())?;
    let wrist_pub =
        advertise::<PoseStamped>(&mut player, &r.topic(&p.wrist_pose_topic), reliable_qos())?;
    let answers =
        subscribe::<HoiTrajectories>(&mut player, &r.topic(&p.trajectories_topic), reliable_qos())?;
    println!(
        "live demo on DDS domain {}{}: publishing {} images",
        p.domain_id,
        if p.loopback_only { " (loopback)" } else { "" },
        bag.messages
            .iter()
            .filter(|m| m.ty == "sensor_msgs/msg/Image")
            .count()
    );
    std::thread::sleep(Duration::from_secs(2)); // discovery
    let mut answered = 0usize;
    let mut images = 0usize;
    let result = (|| -> Result<()> {
        for m in &bag.messages {
            match m.ty.as_str() {
                "std_msgs/msg/String" => {
                    task_pub.publish(typed(m)?).map_err(|e| anyhow!("{e:?}"))?
                }
                "vision_msgs/msg/Detection2DArray" => {
                    det_pub.publish(typed(m)?).map_err(|e| anyhow!("{e:?}"))?
                }
                "geometry_msgs/msg/PoseStamped" => {
                    wrist_pub.publish(typed(m)?).map_err(|e| anyhow!("{e:?}"))?
                }
                "sensor_msgs/msg/Image" => {
                    images += 1;
                    let img: Image = typed(m)?;
                    // Best-effort images may be lost: resend until the answer comes back.
                    let mut got = None;
                    for _ in 0..3 {
                        img_pub.publish(img.clone()).map_err(|e| anyhow!("{e:?}"))?;
                        let t0 = Instant::now();
                        while got.is_none() && t0.elapsed() < Duration::from_secs(60) {
                            if node_thread.is_finished() {
                                bail!("the node stopped");
                            }
                            match answers.take() {
                                Ok(Some((t, _))) => got = Some(t),
                                Ok(None) => std::thread::sleep(Duration::from_millis(20)),
                                Err(e) => bail!("unreadable answer: {e:?}"),
                            }
                        }
                        if got.is_some() {
                            break;
                        }
                    }
                    match got {
                        Some(t) => {
                            answered += 1;
                            println!("{}", describe(&t));
                        }
                        None => println!("no answer for image {images}"),
                    }
                }
                _ => {}
            }
        }
        Ok(())
    })();
    stop.store(true, Ordering::Relaxed);
    let counters = node_thread
        .join()
        .map_err(|_| anyhow!("the node thread panicked"))??;
    result?;
    println!(
        "{images} images published, {answered} answers received over DDS; node counters: {counters:?}"
    );
    if answered == 0 {
        bail!("no answer came back over DDS");
    }
    Ok(())
}
