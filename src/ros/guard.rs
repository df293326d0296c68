//! What the node accepts from peers, checked where it arrives: task texts of bounded length,
//! wrist-pose hints at a plausible distance and in the image's frame, detections in the image's
//! frame. Each refusal is an error naming the field and the problem; the node counts and logs it
//! (rate-limited, escaped) and carries on.

use super::logsafe::printable;
use super::types::{Header, Point};
use anyhow::{Result, bail};

/// The task text to use from a std_msgs/String: trimmed, non-empty, at most `max_chars`.
pub fn check_task(text: &str, max_chars: u32) -> Result<&str> {
    let t = text.trim();
    if t.is_empty() {
        bail!("the task text is empty");
    }
    let n = t.chars().count();
    if n > max_chars as usize {
        bail!(
            "the task text has {n} characters, over max_task_chars {max_chars} ('{}')",
            printable(t, 40)
        );
    }
    Ok(t)
}

/// A wrist position (camera frame, metres) that can anchor an answer: finite and at most
/// `max_distance` from the camera.
pub fn check_wrist_position(p: &Point, max_distance: f64) -> Result<()> {
    let (x, y, z) = (p.x, p.y, p.z);
    if !(x.is_finite() && y.is_finite() && z.is_finite()) {
        bail!("wrist position ({x}, {y}, {z}) is not finite");
    }
    let d = (x * x + y * y + z * z).sqrt();
    if d.is_nan() || d > max_distance {
        bail!(
            "wrist position ({x:.3e}, {y:.3e}, {z:.3e}) is {d:.3e} m from the camera, over max_wrist_distance {max_distance} m"
        );
    }
    Ok(())
}

/// A hint (`what`: "wrist pose", "detections") applies to an image only in the image's frame;
/// an empty frame id on either side is taken as "the camera's".
pub fn check_same_frame(what: &str, hint: &Header, image: &Header) -> Result<()> {
    let (h, i) = (&hint.frame_id, &image.frame_id);
    if !h.is_empty() && !i.is_empty() && h != i {
        bail!(
            "{what} in frame '{}' does not apply to an image in frame '{}'",
            printable(h, 64),
            printable(i, 64)
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tasks_are_bounded() {
        assert_eq!(check_task("  pour kettle \n", 256).unwrap(), "pour kettle");
        assert!(check_task(" \t", 256).is_err());
        let e = check_task(&"x".repeat(300), 256).unwrap_err().to_string();
        assert!(e.contains("300 characters, over max_task_chars 256"), "{e}");
    }

    #[test]
    fn wrist_positions_are_plausible() {
        let p = |x, y, z| Point { x, y, z };
        check_wrist_position(&p(0.1, -0.2, 0.5), 10.0).unwrap();
        let e = check_wrist_position(&p(1e308, 0.0, 0.0), 10.0).unwrap_err();
        assert!(e.to_string().contains("over max_wrist_distance 10"), "{e}");
        // 1e308 squared overflows to inf: still refused, as too far.
        assert!(check_wrist_position(&p(1e308, 1e308, 0.0), 10.0).is_err());
        assert!(check_wrist_position(&p(f64::NAN, 0.0, 0.0), 10.0).is_err());
        assert!(check_wrist_position(&p(0.0, f64::INFINITY, 0.0), 10.0).is_err());
    }

    #[test]
    fn hints_must_share_the_image_frame() {
        let h = |f: &str| Header {
            frame_id: f.into(),
            ..Default::default()
        };
        check_same_frame("wrist pose", &h("cam"), &h("cam")).unwrap();
        check_same_frame("wrist pose", &h(""), &h("cam")).unwrap();
        check_same_frame("wrist pose", &h("cam"), &h("")).unwrap();
        let e = check_same_frame("wrist pose", &h("base_link\n"), &h("cam")).unwrap_err();
        assert!(e.to_string().contains("frame 'base_link\\n'"), "{e}");
    }
}
