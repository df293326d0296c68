//! Connecting to perception stacks: the one image transport the node subscribes to, as an
//! independent DDS implementation (Python Cyclone DDS reading discovery, as `ros2 topic info`
//! does) sees it. Test domains 190-199, loopback only.

mod common;

use common::{Killed, python};
use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Command, Stdio};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The DDS topics a node started with `ros_args` subscribes to, from discovery.
fn subscriptions(domain: u32, ros_args: &[&str]) -> Vec<String> {
    let mut node = Killed::new(
        Command::new(env!("CARGO_BIN_EXE_sight"))
            .current_dir(root())
            .args(["node", "--ros-args", "-p"])
            .arg(format!("domain_id:={domain}"))
            .args(["-p", "loopback_only:=true"])
            .args(ros_args)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let mut peer = Command::new(python())
        .current_dir(root().join("tests/peers"))
        .args(["names_peer.py", &domain.to_string(), "3"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let first = BufReader::new(peer.stdout.take().unwrap())
        .lines()
        .next()
        .expect("the names peer printed nothing")
        .unwrap();
    assert!(node.alive(), "the node exited");
    // SIGTERM: the node disposes its participant, so the peer sees it leave at once.
    // SAFETY: signalling our own child.
    unsafe { libc::kill(node.child().id() as i32, libc::SIGTERM) };
    let _ = writeln!(peer.stdin.as_mut().unwrap(), "go");
    let _ = peer.wait();
    let seen: serde_json::Value = serde_json::from_str(&first).unwrap();
    seen["subscriptions"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|e| e["topic"].as_str().map(str::to_string))
        .collect()
}

fn images(subs: &[String]) -> Vec<&str> {
    subs.iter()
        .map(String::as_str)
        .filter(|t| t.contains("image"))
        .collect()
}

#[test]
fn one_image_transport_is_subscribed_as_image_transport_names_it() {
    // Default raw: the raw topic only, so a camera driver's compressed publisher has no
    // subscriber and encodes nothing.
    let subs = subscriptions(190, &[]);
    assert_eq!(images(&subs), ["rt/camera/image_raw"], "{subs:?}");
    // compressed: image_transport's name, the (remapped, namespaced) base topic + /compressed.
    let subs = subscriptions(
        191,
        &[
            "-p",
            "image_transport:=compressed",
            "-r",
            "__ns:=/arm1",
            "-r",
            "camera/image_raw:=usb_cam/image_raw",
        ],
    );
    assert_eq!(
        images(&subs),
        ["rt/arm1/usb_cam/image_raw/compressed"],
        "{subs:?}"
    );
    // An explicit compressed_image_topic wins.
    let subs = subscriptions(
        192,
        &[
            "-p",
            "image_transport:=compressed",
            "-p",
            "compressed_image_topic:=/cam/jpeg",
        ],
    );
    assert!(subs.iter().any(|t| t == "rt/cam/jpeg"), "{subs:?}");
    assert!(images(&subs).is_empty(), "{subs:?}");
}

#[test]
fn an_unknown_image_transport_is_refused_naming_the_known_ones() {
    let out = common::sight(&["node", "--ros-args", "-p", "image_transport:=theora"]);
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("image_transport 'theora' is not one of raw, compressed"),
        "{e}"
    );
}
