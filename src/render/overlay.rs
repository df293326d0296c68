//! The forecast drawn over its own input image: the answer's first frame (hand skeletons, object
//! part axes and the posed mesh) and its paths (wrists and object over every frame), projected with
//! the camera's pinhole intrinsics, so that one look shows whether the forecast starts where the
//! photo has the hand and the object.
//!
//! Points are in the camera optical frame (REP-103: x right, y down, z forward). An answer that no
//! wrist position anchors has its origin at the right wrist's first-frame position; it is drawn
//! with that origin on the ray through the wrist pixel at an assumed depth, and the caption says so.

use super::text::draw_text;
use super::{Camera, Drawable, Intrinsics, Look};
use crate::geometry::mesh::Mesh;
use crate::hand::HandModel;
use crate::motion::{Motion, Side};
use image::{Rgb, RgbImage};
use nalgebra::{Isometry3, Vector3};

/// Horizontal field of view assumed when no intrinsics are known, radians: the middle of the
/// synthetic world's camera range (uniform in 0.9..1.2 rad), about 60 degrees.
pub const DEFAULT_FOV_X: f64 = 1.05;

/// Depth (metres along the optical axis) assumed for the right wrist of an unanchored answer: the
/// median first-frame wrist depth of the synthetic world's ground truth, 0.36 m (10-90 % 0.29-0.51
/// m; docs/data-format.md): the world the embedded model was trained in.
pub const DEFAULT_WRIST_DEPTH: f64 = 0.36;

/// Points nearer the camera than this (metres) are not drawn: their projection is meaningless.
const NEAR: f64 = 0.01;

/// Parent of each of the 21 OpenPose joints (the wrist is its own).
const OPENPOSE_PARENT: [usize; 21] = [
    0, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19,
];

/// Why an overlay cannot be drawn.
#[derive(Debug, thiserror::Error)]
pub enum OverlayError {
    /// Intrinsics that are not finite, or focal lengths that are not positive.
    #[error("intrinsics {0}: focal lengths must be positive and every value finite")]
    Intrinsics(String),
    /// A text that is not "FX,FY,CX,CY".
    #[error("'{0}' is not FX,FY,CX,CY (four numbers, pixels)")]
    IntrinsicsText(String),
    /// A wrist depth that is not a positive finite number of metres.
    #[error("wrist depth {0} m is not a positive finite number")]
    Depth(f64),
    /// A wrist pixel that is not finite.
    #[error("wrist pixel ({0}, {1}) is not finite")]
    Pixel(f64, f64),
    /// An empty input image.
    #[error("the input image is empty")]
    EmptyImage,
    /// Posing a hand failed.
    #[error("posing the hand: {0}")]
    Hand(#[from] candle_core::Error),
}

/// Where the answer's frame sits in the camera.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Anchor {
    /// The answer is in the camera optical frame (a wrist position anchored it).
    Camera,
    /// The answer's origin is the right wrist's first-frame position (camera axes); it is placed
    /// on the ray through `wrist_px` at `depth` metres along the optical axis.
    WristOrigin {
        /// The wrist pixel (the crop centre).
        wrist_px: (f64, f64),
        /// The assumed depth of the wrist, metres.
        depth: f64,
    },
}

/// How to project an answer into its input image.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    /// The camera's intrinsics, at the input image's size.
    pub intrinsics: Intrinsics,
    /// Whether the intrinsics were assumed ([`DEFAULT_FOV_X`]) rather than given.
    pub intrinsics_assumed: bool,
    /// The answer's frame.
    pub anchor: Anchor,
    /// Drawn pixels per image pixel: 2 makes the skeleton of a small image's hand legible.
    pub zoom: u32,
}

impl View {
    /// A view of a `width x height` image: `given` intrinsics (fx, fy, cx, cy) or, without them,
    /// [`DEFAULT_FOV_X`]; checks that every number is usable.
    pub fn new(
        width: u32,
        height: u32,
        given: Option<[f64; 4]>,
        anchor: Anchor,
    ) -> Result<View, OverlayError> {
        let intrinsics = match given {
            Some([fx, fy, cx, cy]) => Intrinsics {
                fx,
                fy,
                cx,
                cy,
                width,
                height,
            },
            None => Intrinsics::from_fov(width, height, DEFAULT_FOV_X),
        };
        let k = &intrinsics;
        if ![k.fx, k.fy, k.cx, k.cy].iter().all(|x| x.is_finite()) || k.fx <= 0.0 || k.fy <= 0.0 {
            return Err(OverlayError::Intrinsics(format!(
                "{}, {}, {}, {}",
                k.fx, k.fy, k.cx, k.cy
            )));
        }
        if let Anchor::WristOrigin { wrist_px, depth } = anchor {
            if !(depth.is_finite() && depth > 0.0) {
                return Err(OverlayError::Depth(depth));
            }
            if !(wrist_px.0.is_finite() && wrist_px.1.is_finite()) {
                return Err(OverlayError::Pixel(wrist_px.0, wrist_px.1));
            }
        }
        Ok(View {
            intrinsics,
            intrinsics_assumed: given.is_none(),
            anchor,
            zoom: 1,
        })
    }

    /// The view with [`View::zoom`] 2 for an image under 400 pixels wide, so that its hand's
    /// joints stay apart.
    pub fn legible(self) -> View {
        View {
            zoom: if self.intrinsics.width < 400 { 2 } else { 1 },
            ..self
        }
    }

    /// The intrinsics of the drawing: [`View::intrinsics`] times [`View::zoom`].
    pub fn drawn(&self) -> Intrinsics {
        let (k, z) = (self.intrinsics, self.zoom.max(1));
        let s = z as f64;
        Intrinsics {
            fx: k.fx * s,
            fy: k.fy * s,
            cx: k.cx * s,
            cy: k.cy * s,
            width: k.width * z,
            height: k.height * z,
        }
    }

    /// Where the answer's origin is in the camera frame.
    pub fn origin(&self) -> Vector3<f64> {
        match self.anchor {
            Anchor::Camera => Vector3::zeros(),
            Anchor::WristOrigin { wrist_px, depth } => unproject(&self.intrinsics, wrist_px, depth),
        }
    }

    /// The caption lines that say how the picture was placed.
    pub fn caption(&self) -> Vec<String> {
        let k = &self.intrinsics;
        let anchor = match self.anchor {
            Anchor::Camera => "anchored in the camera frame".to_string(),
            Anchor::WristOrigin { depth, .. } => {
                format!("unanchored: wrist depth assumed {depth:.2} m")
            }
        };
        let intrinsics = if self.intrinsics_assumed {
            format!(
                "intrinsics assumed: {:.0} deg field of view",
                DEFAULT_FOV_X.to_degrees()
            )
        } else {
            format!(
                "intrinsics fx {:.1} fy {:.1} cx {:.1} cy {:.1}",
                k.fx, k.fy, k.cx, k.cy
            )
        };
        vec![anchor, intrinsics]
    }
}

/// Parses "FX,FY,CX,CY" (pixels).
pub fn parse_intrinsics(s: &str) -> Result<[f64; 4], OverlayError> {
    let bad = || OverlayError::IntrinsicsText(s.to_string());
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|_| bad()))
        .collect::<Result<_, _>>()?;
    let k: [f64; 4] = v.try_into().map_err(|_| bad())?;
    if !k.iter().all(|x| x.is_finite()) || k[0] <= 0.0 || k[1] <= 0.0 {
        return Err(OverlayError::Intrinsics(s.to_string()));
    }
    Ok(k)
}

/// The point at `depth` metres along the optical axis on the ray through pixel `px`.
pub fn unproject(k: &Intrinsics, px: (f64, f64), depth: f64) -> Vector3<f64> {
    Vector3::new(
        (px.0 - k.cx) / k.fx * depth,
        (px.1 - k.cy) / k.fy * depth,
        depth,
    )
}

/// Colours of the drawing.
const RIGHT: Rgb<u8> = Rgb([255, 120, 30]);
const LEFT: Rgb<u8> = Rgb([235, 70, 235]);
const OBJECT: Rgb<u8> = Rgb([40, 210, 255]);
const TRUTH: Rgb<u8> = Rgb([70, 235, 70]);
const SHADOW: Rgb<u8> = Rgb([0, 0, 0]);
const AXES: [Rgb<u8>; 3] = [Rgb([255, 50, 50]), Rgb([50, 255, 50]), Rgb([70, 110, 255])];

/// A motion to draw with its hands posed once: 21 joints per hand per frame.
struct Posed<'a> {
    motion: &'a Motion,
    joints: &'a [Joints],
}

/// One hand's 21 joints per frame: `[frame][joint]`.
type Joints = Vec<Vec<[f64; 3]>>;

/// `motion` moved by `shift`, with each hand's joints.
fn pose(
    motion: &Motion,
    shift: &Vector3<f64>,
    right: &HandModel,
    left: &HandModel,
) -> Result<(Motion, Vec<Joints>), OverlayError> {
    let mut m = motion.clone();
    m.translate(shift);
    let mut joints = Vec::new();
    for h in &m.hands {
        let model = if h.side == Side::Right { right } else { left };
        joints.push(model.forward_track_joints(h)?);
    }
    Ok((m, joints))
}

/// The forecast over `image`: `motion` (the answer, in the frame `view.anchor` names) placed in the
/// camera, its first frame and paths drawn, the object's `object_parts` meshes posed in frame 0
/// (none: only the parts' axes), and `truth` (a dataset sequence's ground truth, camera frame) in
/// green underneath when given. The panel is the image with the caption lines below it.
pub fn overlay(
    image: &RgbImage,
    motion: &Motion,
    object_parts: &[Mesh],
    view: &View,
    truth: Option<&Motion>,
    right: &HandModel,
    left: &HandModel,
) -> Result<RgbImage, OverlayError> {
    if image.width() == 0 || image.height() == 0 {
        return Err(OverlayError::EmptyImage);
    }
    let k = view.drawn();
    let mut img = if (image.width(), image.height()) == (k.width, k.height) {
        image.clone()
    } else {
        image::imageops::resize(
            image,
            k.width,
            k.height,
            image::imageops::FilterType::Triangle,
        )
    };
    let (placed, joints) = pose(motion, &view.origin(), right, left)?;
    let shown = Posed {
        motion: &placed,
        joints: &joints,
    };
    // The posed mesh first, translucent, so the lines stay on top of it.
    if let Some(o) = &shown.motion.object {
        let meshes: Vec<Mesh> = object_parts
            .iter()
            .zip(&o.parts)
            .filter_map(|(m, track)| track.first().map(|p| m.transformed(p)))
            .collect();
        let d: Vec<Drawable> = meshes
            .iter()
            .map(|m| Drawable {
                mesh: m,
                colour: [0.16, 0.82, 1.0],
            })
            .collect();
        let cam = Camera {
            intrinsics: k,
            pose: Isometry3::identity(),
        };
        img = super::render_over(&cam, &mesh_look(), &d, &img, 0.4);
    }
    let truth = match truth {
        Some(t) => Some(pose(t, &Vector3::zeros(), right, left)?),
        None => None,
    };
    if let Some((t, j)) = &truth {
        let p = Posed {
            motion: t,
            joints: j,
        };
        draw_paths(&mut img, &k, &p, Some(TRUTH));
        draw_first_frame(&mut img, &k, &p, Some(TRUTH));
    }
    draw_paths(&mut img, &k, &shown, None);
    draw_first_frame(&mut img, &k, &shown, None);
    // Where the unanchored answer's origin was put: the gap to its wrist is the sample's own error.
    if let Anchor::WristOrigin { .. } = view.anchor
        && let Some((u, v)) = project_near(&k, &view.origin())
    {
        cross(&mut img, u, v, 7.0, SHADOW, 3);
        cross(&mut img, u, v, 6.0, Rgb([255, 255, 255]), 1);
    }
    Ok(with_caption(&img, view, truth.is_some(), shown.motion.fps))
}

fn mesh_look() -> Look {
    Look {
        light: Vector3::new(0.3, -1.0, -0.6),
        ambient: 0.45,
        ground: None,
        checker: 0.0,
        sky: ([1.0; 3], [1.0; 3]),
    }
}

/// The right wrist's, the left wrist's and the object's paths over every frame, fading from opaque
/// at frame 0, with a dot at every whole second (the forecast's; the truth's, in `colour`, dashed).
fn draw_paths(img: &mut RgbImage, k: &Intrinsics, p: &Posed, colour: Option<Rgb<u8>>) {
    let m = p.motion;
    let mut paths: Vec<(Vec<Vector3<f64>>, Rgb<u8>)> = Vec::new();
    for h in &m.hands {
        let c = if h.side == Side::Right { RIGHT } else { LEFT };
        paths.push((h.wrist.clone(), colour.unwrap_or(c)));
    }
    if let Some(base) = m.object.as_ref().and_then(|o| o.parts.first()) {
        paths.push((
            base.iter().map(|q| q.translation.vector).collect(),
            colour.unwrap_or(OBJECT),
        ));
    }
    let per_second = if m.fps.is_finite() && m.fps > 0.0 {
        m.fps
    } else {
        f64::INFINITY
    };
    // The truth's paths are dashed (about 24 dashes over the sequence) so that crossing paths of
    // the truth and the forecast stay apart.
    let dash = (pts_len(&paths) / 48).max(1);
    for (pts, c) in &paths {
        let n = pts.len().max(2) as f64;
        for (i, w) in pts.windows(2).enumerate() {
            if colour.is_some() && (i / dash) % 2 == 1 {
                continue;
            }
            let alpha = 1.0 - 0.7 * i as f64 / (n - 1.0);
            segment3(img, k, &w[0], &w[1], SHADOW, 0.5 * alpha, 3);
            segment3(img, k, &w[0], &w[1], *c, alpha, 1);
        }
        // The truth goes without ticks: the forecast's are what a reader compares.
        let mut s = if colour.is_some() { f64::INFINITY } else { 1.0 };
        while (s * per_second).round() < pts.len() as f64 {
            let f = (s * per_second).round() as usize;
            if let Some((u, v)) = project_near(k, &pts[f]) {
                disc(img, u, v, 3.0, SHADOW, 0.8);
                disc(img, u, v, 2.0, *c, 1.0);
            }
            s += 1.0;
        }
    }
}

fn pts_len(paths: &[(Vec<Vector3<f64>>, Rgb<u8>)]) -> usize {
    paths.iter().map(|p| p.0.len()).max().unwrap_or(0)
}

/// Frame 0: each hand's 21 joints and bones and, for the forecast (`colour` None), the object
/// parts' origins and axes (4 cm: x red, y green, z blue).
fn draw_first_frame(img: &mut RgbImage, k: &Intrinsics, p: &Posed, colour: Option<Rgb<u8>>) {
    let m = p.motion;
    if let Some(o) = m.object.as_ref().filter(|_| colour.is_none()) {
        for part in &o.parts {
            let Some(q) = part.first() else { continue };
            let origin = q.translation.vector;
            for (axis, c) in AXES.iter().enumerate() {
                let tip = q * nalgebra::Point3::from(Vector3::ith(axis, 0.04));
                segment3(img, k, &origin, &tip.coords, SHADOW, 0.6, 4);
                segment3(img, k, &origin, &tip.coords, *c, 1.0, 2);
            }
        }
    }
    for (h, joints) in m.hands.iter().zip(p.joints) {
        let Some(js) = joints.first() else { continue };
        let c = colour.unwrap_or(if h.side == Side::Right { RIGHT } else { LEFT });
        let js: Vec<Vector3<f64>> = js.iter().map(|j| Vector3::from(*j)).collect();
        for (j, &parent) in OPENPOSE_PARENT.iter().enumerate().skip(1) {
            if let (Some(a), Some(b)) = (js.get(parent), js.get(j)) {
                segment3(img, k, a, b, SHADOW, 0.6, 3);
                segment3(img, k, a, b, c, 1.0, 1);
            }
        }
        for (j, q) in js.iter().enumerate() {
            if let Some((u, v)) = project_near(k, q) {
                let r = if j == 0 { 3.5 } else { 2.0 };
                disc(img, u, v, r + 1.0, SHADOW, 0.8);
                disc(img, u, v, r, c, 1.0);
            }
        }
    }
}

/// The image with the caption below it: how it was placed, then the legend in its colours.
fn with_caption(img: &RgbImage, view: &View, truth: bool, fps: f64) -> RgbImage {
    // The strip's captions are at scale 1 too; 2 only where the panel is wide enough to need it.
    let scale: u32 = if img.width() >= 1000 { 2 } else { 1 };
    let chars = (img.width() / (8 * scale)).max(1) as usize;
    let mut lines: Vec<Vec<(String, Rgb<u8>)>> = Vec::new();
    let ink = Rgb([20, 20, 20]);
    for l in std::iter::once("forecast over the input image".to_string()).chain(view.caption()) {
        lines.extend(wrap(&l, chars).into_iter().map(|s| vec![(s, ink)]));
    }
    let mut legend = vec![
        ("right hand".to_string(), darker(RIGHT)),
        ("  left hand".to_string(), darker(LEFT)),
        ("  object".to_string(), darker(OBJECT)),
    ];
    if truth {
        legend.push(("  truth".to_string(), darker(TRUTH)));
    }
    lines.push(legend);
    if let Anchor::WristOrigin { .. } = view.anchor {
        lines.push(vec![(
            "+: the wrist pixel, the answer's origin".to_string(),
            ink,
        )]);
    }
    if fps.is_finite() && fps > 0.0 {
        lines.push(vec![(
            "frame 0 joints, paths fading, dots 1 s apart".to_string(),
            ink,
        )]);
    }
    let line_h = 11 * scale;
    let mut out = RgbImage::from_pixel(
        img.width(),
        img.height() + 4 * scale + line_h * lines.len() as u32,
        Rgb([255, 255, 255]),
    );
    image::imageops::overlay(&mut out, img, 0, 0);
    for (i, line) in lines.iter().enumerate() {
        let y = (img.height() + 3 * scale + i as u32 * line_h) as i64;
        let mut x = 2i64;
        for (text, c) in line {
            let text: String = text.chars().take(chars).collect();
            draw_text(&mut out, x, y, &text, scale, *c);
            x += (text.chars().count() as u32 * 8 * scale) as i64;
        }
    }
    out
}

/// A colour dark enough to read on white.
fn darker(c: Rgb<u8>) -> Rgb<u8> {
    Rgb(c.0.map(|x| (x as f64 * 0.75) as u8))
}

/// Words of `text` in lines of at most `chars` characters (a longer word is cut).
fn wrap(text: &str, chars: usize) -> Vec<String> {
    let mut lines = Vec::new();
    let mut cur = String::new();
    for w in text.split_whitespace() {
        if !cur.is_empty() && cur.chars().count() + 1 + w.chars().count() > chars {
            lines.push(std::mem::take(&mut cur));
        }
        if !cur.is_empty() {
            cur.push(' ');
        }
        cur.push_str(w);
    }
    if !cur.is_empty() {
        lines.push(cur);
    }
    lines
}

/// The pixel of a camera-frame point at least [`NEAR`] in front of the camera.
fn project_near(k: &Intrinsics, p: &Vector3<f64>) -> Option<(f64, f64)> {
    if !p.z.is_finite() || p.z < NEAR {
        return None;
    }
    k.project(p).filter(|(u, v)| u.is_finite() && v.is_finite())
}

/// The segment a-b (camera frame), cut at the near plane, projected and drawn `width` pixels wide.
fn segment3(
    img: &mut RgbImage,
    k: &Intrinsics,
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    c: Rgb<u8>,
    alpha: f64,
    width: u32,
) {
    if !(a.iter().chain(b.iter()).all(|x| x.is_finite())) || (a.z < NEAR && b.z < NEAR) {
        return;
    }
    // The part behind the near plane would project mirrored: keep only the part in front.
    let cut = |front: &Vector3<f64>, back: &Vector3<f64>| {
        let t = (front.z - NEAR) / (front.z - back.z);
        front + (back - front) * t
    };
    let (a, b) = match (a.z >= NEAR, b.z >= NEAR) {
        (true, true) => (*a, *b),
        (true, false) => (*a, cut(a, b)),
        _ => (cut(b, a), *b),
    };
    if let (Some(p), Some(q)) = (project_near(k, &a), project_near(k, &b)) {
        segment2(img, p, q, c, alpha, width);
    }
}

/// The segment p-q (pixels), clipped to the image, `width` pixels wide.
fn segment2(img: &mut RgbImage, p: (f64, f64), q: (f64, f64), c: Rgb<u8>, alpha: f64, width: u32) {
    let pad = width as f64 + 1.0;
    let (w, h) = (img.width() as f64 + pad, img.height() as f64 + pad);
    // Liang-Barsky against the padded image, so that far-off points cost nothing.
    let (dx, dy) = (q.0 - p.0, q.1 - p.1);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (pk, qk) in [
        (-dx, p.0 + pad),
        (dx, w - p.0),
        (-dy, p.1 + pad),
        (dy, h - p.1),
    ] {
        if pk == 0.0 {
            if qk < 0.0 {
                return;
            }
        } else {
            let r = qk / pk;
            if pk < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    if t0 > t1 {
        return;
    }
    let (x0, y0) = (p.0 + t0 * dx, p.1 + t0 * dy);
    let (x1, y1) = (p.0 + t1 * dx, p.1 + t1 * dy);
    let steps = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
    let r = (width as f64 - 1.0) / 2.0;
    for i in 0..=steps {
        let t = i as f64 / steps as f64;
        let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
        if r <= 0.0 {
            put(img, x.floor() as i64, y.floor() as i64, c, alpha);
        } else {
            square(img, x, y, r, c, alpha);
        }
    }
}

/// A filled square of half-width `r` around (x, y). Consecutive steps of a line overlap, so a
/// translucent wide line blends some pixels more than once: it only looks a little darker.
fn square(img: &mut RgbImage, x: f64, y: f64, r: f64, c: Rgb<u8>, alpha: f64) {
    let (xa, xb) = ((x - r).floor() as i64, (x + r).floor() as i64);
    let (ya, yb) = ((y - r).floor() as i64, (y + r).floor() as i64);
    for py in ya..=yb {
        for px in xa..=xb {
            put(img, px, py, c, alpha);
        }
    }
}

/// A "+" of half-size `r` pixels at (u, v), `width` pixels thick.
fn cross(img: &mut RgbImage, u: f64, v: f64, r: f64, c: Rgb<u8>, width: u32) {
    segment2(img, (u - r, v), (u + r, v), c, 1.0, width);
    segment2(img, (u, v - r), (u, v + r), c, 1.0, width);
}

/// A filled disc of radius `r` pixels around (u, v).
fn disc(img: &mut RgbImage, u: f64, v: f64, r: f64, c: Rgb<u8>, alpha: f64) {
    let (xa, xb) = ((u - r).floor() as i64, (u + r).ceil() as i64);
    let (ya, yb) = ((v - r).floor() as i64, (v + r).ceil() as i64);
    for py in ya..=yb {
        for px in xa..=xb {
            let (dx, dy) = (px as f64 + 0.5 - u, py as f64 + 0.5 - v);
            if dx * dx + dy * dy <= r * r {
                put(img, px, py, c, alpha);
            }
        }
    }
}

/// Blends colour `c` into pixel (x, y) with weight `alpha`; pixels outside the image are skipped.
fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>, alpha: f64) {
    if x < 0 || y < 0 || x >= img.width() as i64 || y >= img.height() as i64 {
        return;
    }
    let a = alpha.clamp(0.0, 1.0);
    let px = img.get_pixel_mut(x as u32, y as u32);
    *px = Rgb(std::array::from_fn(|i| {
        (c.0[i] as f64 * a + px.0[i] as f64 * (1.0 - a)).round() as u8
    }));
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hand::builtin::builtin;
    use crate::motion::{BETAS, HAND_JOINTS, HandTrack, ObjectTrack};
    use nalgebra::{Rotation3, Translation3, UnitQuaternion};

    /// A right hand whose wrist moves from `start` by `step` per frame, holding a part 5 cm to its
    /// right, over 48 frames at 7.5 fps.
    fn motion(start: Vector3<f64>, step: Vector3<f64>) -> Motion {
        let n = 48;
        let wrist: Vec<Vector3<f64>> = (0..n).map(|f| start + step * f as f64).collect();
        let part = wrist
            .iter()
            .map(|w| {
                Isometry3::from_parts(
                    Translation3::from(w + Vector3::new(0.05, 0.0, 0.0)),
                    UnitQuaternion::identity(),
                )
            })
            .collect();
        Motion {
            fps: 7.5,
            hands: vec![HandTrack {
                side: Side::Right,
                rotations: vec![[Rotation3::identity(); HAND_JOINTS]; n],
                wrist,
                betas: [0.0; BETAS],
            }],
            object: Some(ObjectTrack { parts: vec![part] }),
        }
    }

    fn grey(w: u32, h: u32) -> RgbImage {
        RgbImage::from_pixel(w, h, Rgb([128, 128, 128]))
    }

    fn changed(out: &RgbImage, input: &RgbImage, (u, v): (f64, f64)) -> bool {
        // Within a pixel of (u, v): lines and dots are centred on the projection.
        (-1i64..=1).any(|dy| {
            (-1i64..=1).any(|dx| {
                let (x, y) = (u.floor() as i64 + dx, v.floor() as i64 + dy);
                x >= 0
                    && y >= 0
                    && (x as u32) < input.width()
                    && (y as u32) < input.height()
                    && out.get_pixel(x as u32, y as u32) != input.get_pixel(x as u32, y as u32)
            })
        })
    }

    #[test]
    fn a_known_point_lands_on_its_pixel() {
        let v = View::new(640, 480, Some([500.0, 400.0, 320.0, 240.0]), Anchor::Camera).unwrap();
        let (u, w) = v
            .intrinsics
            .project(&Vector3::new(0.1, -0.05, 1.0))
            .unwrap();
        assert!(
            (u - 370.0).abs() < 1e-9 && (w - 220.0).abs() < 1e-9,
            "{u} {w}"
        );
        assert_eq!(v.origin(), Vector3::zeros());
        assert!(!v.intrinsics_assumed);
        // Without intrinsics: the default field of view, principal point at the centre.
        let d = View::new(256, 256, None, Anchor::Camera).unwrap();
        assert!(d.intrinsics_assumed);
        assert_eq!((d.intrinsics.cx, d.intrinsics.cy), (128.0, 128.0));
        let edge = d
            .intrinsics
            .project(&Vector3::new((DEFAULT_FOV_X / 2.0).tan(), 0.0, 1.0))
            .unwrap();
        assert!((edge.0 - 256.0).abs() < 1e-9, "{edge:?}");
        assert!(d.caption()[1].contains("assumed"));
    }

    #[test]
    fn the_unanchored_origin_lands_on_the_wrist_pixel() {
        for (w, h, k) in [
            (256, 256, None),
            (640, 480, Some([610.0, 605.0, 318.5, 243.25])),
        ] {
            let px = (100.3, 150.7);
            let v = View::new(
                w,
                h,
                k,
                Anchor::WristOrigin {
                    wrist_px: px,
                    depth: 0.5,
                },
            )
            .unwrap();
            let o = v.origin();
            assert_eq!(o.z, 0.5);
            let (u, y) = v.intrinsics.project(&o).unwrap();
            assert!(
                (u - px.0).abs() < 1e-9 && (y - px.1).abs() < 1e-9,
                "{u} {y}"
            );
            assert_eq!(v.caption()[0], "unanchored: wrist depth assumed 0.50 m");
        }
    }

    #[test]
    fn bad_numbers_are_refused() {
        assert_eq!(
            parse_intrinsics("500, 501,320,240.5").unwrap(),
            [500.0, 501.0, 320.0, 240.5]
        );
        for bad in [
            "500,500,320",
            "a,b,c,d",
            "0,500,320,240",
            "500,500,NaN,240",
            "",
        ] {
            assert!(parse_intrinsics(bad).is_err(), "{bad}");
        }
        for depth in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let a = Anchor::WristOrigin {
                wrist_px: (1.0, 1.0),
                depth,
            };
            assert!(View::new(64, 64, None, a).is_err(), "{depth}");
        }
        assert!(View::new(64, 64, Some([-1.0, 1.0, 0.0, 0.0]), Anchor::Camera).is_err());
        let empty = RgbImage::new(0, 0);
        let v = View::new(64, 64, None, Anchor::Camera).unwrap();
        let (r, l) = (builtin(Side::Right), builtin(Side::Left));
        let m = motion(Vector3::new(0.0, 0.0, 0.5), Vector3::zeros());
        assert!(matches!(
            overlay(&empty, &m, &[], &v, None, &r, &l),
            Err(OverlayError::EmptyImage)
        ));
    }

    #[test]
    fn the_first_frame_is_drawn_where_it_projects() {
        let (r, l) = (builtin(Side::Right), builtin(Side::Left));
        let cube = crate::geometry::tube::slab(
            Vector3::new(-0.02, 0.0, 0.0),
            Vector3::new(0.02, 0.0, 0.0),
            0.02,
            0.02,
            Vector3::z(),
            2,
        );
        for (w, h) in [(256, 256), (640, 480)] {
            let input = grey(w, h);
            // Anchored: the motion is in the camera frame.
            let m = motion(
                Vector3::new(-0.05, 0.02, 0.45),
                Vector3::new(0.002, -0.001, 0.0),
            );
            let v = View::new(w, h, None, Anchor::Camera).unwrap();
            let out = overlay(
                &input,
                &m,
                std::slice::from_ref(&cube),
                &v,
                Some(&m),
                &r,
                &l,
            )
            .unwrap();
            assert_eq!(out.width(), w);
            assert!(out.height() > h, "the caption goes below the image");
            let joints = r.forward_track_joints(&m.hands[0]).unwrap();
            for j in [0, 4, 8, 12, 20] {
                let px = v.intrinsics.project(&Vector3::from(joints[0][j])).unwrap();
                assert!(changed(&out, &input, px), "{w}x{h}: joint {j} at {px:?}");
            }
            let part = m.object.as_ref().unwrap().parts[0][0].translation.vector;
            let px = v.intrinsics.project(&part).unwrap();
            assert!(
                changed(&out, &input, px),
                "{w}x{h}: object origin at {px:?}"
            );
            // Nothing is drawn far from the hand, the object and their paths.
            for (x, y) in [(0, 0), (w - 1, 0), (w - 1, h - 1), (0, h - 1)] {
                assert_eq!(
                    out.get_pixel(x, y),
                    input.get_pixel(x, y),
                    "{w}x{h}: ({x}, {y})"
                );
            }
            // Unanchored: the same motion relative to its first wrist lands on the wrist pixel.
            let mut rel = m.clone();
            rel.translate(&-m.hands[0].wrist[0]);
            let px = (w as f64 * 0.4, h as f64 * 0.6);
            let v = View::new(
                w,
                h,
                None,
                Anchor::WristOrigin {
                    wrist_px: px,
                    depth: DEFAULT_WRIST_DEPTH,
                },
            )
            .unwrap();
            let out = overlay(&input, &rel, &[], &v, None, &r, &l).unwrap();
            assert!(changed(&out, &input, px), "{w}x{h}: wrist at {px:?}");
            assert_eq!(out.get_pixel(0, 0), input.get_pixel(0, 0));
            // Zoomed: the same place at twice the pixel.
            let z = v.legible();
            let big = overlay(&input, &rel, &[], &z, None, &r, &l).unwrap();
            assert_eq!(big.width(), w * z.zoom);
            let grown = image::imageops::resize(
                &input,
                w * z.zoom,
                h * z.zoom,
                image::imageops::FilterType::Triangle,
            );
            let at = (px.0 * z.zoom as f64, px.1 * z.zoom as f64);
            assert!(changed(&big, &grown, at), "{w}x{h} zoomed: wrist at {at:?}");
        }
    }

    #[test]
    fn points_behind_the_camera_or_off_the_image_are_clipped() {
        let (r, l) = (builtin(Side::Right), builtin(Side::Left));
        for (w, h) in [(256, 256), (640, 480)] {
            let input = grey(w, h);
            let v = View::new(w, h, None, Anchor::Camera).unwrap();
            for (start, step) in [
                // From in front of the camera to behind it.
                (Vector3::new(0.0, 0.0, 0.5), Vector3::new(0.0, 0.0, -0.03)),
                // Wholly behind it.
                (Vector3::new(0.0, 0.0, -0.5), Vector3::new(0.01, 0.0, 0.0)),
                // Far off the image on every side, and through the camera's centre.
                (
                    Vector3::new(-50.0, -30.0, 0.3),
                    Vector3::new(2.0, 1.5, -0.01),
                ),
                (Vector3::new(1e9, 1e9, 1e-7), Vector3::new(-1e8, 0.0, 0.0)),
                (Vector3::new(0.0, 0.0, 0.0), Vector3::zeros()),
            ] {
                let m = motion(start, step);
                let out = overlay(&input, &m, &[], &v, Some(&m), &r, &l).unwrap();
                assert_eq!(out.width(), w);
            }
            // Wholly behind the camera: nothing of it is drawn.
            let m = motion(Vector3::new(0.0, 0.0, -0.5), Vector3::new(0.01, 0.0, 0.0));
            let out = overlay(&input, &m, &[], &v, None, &r, &l).unwrap();
            let top = image::imageops::crop_imm(&out, 0, 0, w, h).to_image();
            assert_eq!(top, input, "{w}x{h}");
        }
    }

    #[test]
    fn captions_wrap_to_the_width() {
        let lines = wrap("unanchored: wrist depth assumed 0.50 m", 32);
        assert_eq!(lines, ["unanchored: wrist depth assumed", "0.50 m"]);
        assert!(wrap("", 10).is_empty());
    }
}
