//! The project's rasteriser: a small z-buffer renderer for synthetic images, previews and contact
//! sheets. Deterministic (no threads, no randomness) so that images depend only on their inputs.
//!
//! Cameras follow the ROS optical-frame convention: +z forward, +x right, +y down; the camera pose
//! maps camera coordinates into the world frame.

pub mod overlay;
pub mod preview;
pub mod text;

use crate::geometry::mesh::Mesh;
use image::{Rgb, RgbImage};
use nalgebra::{Isometry3, Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics, pixels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Focal length along x.
    pub fx: f64,
    /// Focal length along y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
}

impl Intrinsics {
    /// Intrinsics of a `width x height` image with the given horizontal field of view (radians).
    pub fn from_fov(width: u32, height: u32, fov_x: f64) -> Intrinsics {
        let f = width as f64 / 2.0 / (fov_x / 2.0).tan();
        Intrinsics {
            fx: f,
            fy: f,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
            width,
            height,
        }
    }

    /// Pixel `(u, v)` of a point in the camera optical frame, if in front of the camera.
    pub fn project(&self, p: &Vector3<f64>) -> Option<(f64, f64)> {
        (p.z > 1e-6).then(|| (self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }
}

/// A camera: intrinsics and its pose in the world (camera optical frame -> world).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Pinhole intrinsics.
    pub intrinsics: Intrinsics,
    /// Camera-to-world pose.
    pub pose: Isometry3<f64>,
}

impl Camera {
    /// A camera at `eye` looking at `target`, with the image's up direction close to `up`.
    pub fn look_at(
        intrinsics: Intrinsics,
        eye: Vector3<f64>,
        target: Vector3<f64>,
        up: Vector3<f64>,
    ) -> Camera {
        let z = (target - eye).normalize();
        let x = z.cross(&up).normalize(); // right
        let y = z.cross(&x); // down
        let rot =
            nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[x, y, z]));
        Camera {
            intrinsics,
            pose: Isometry3::from_parts(
                eye.into(),
                nalgebra::UnitQuaternion::from_rotation_matrix(&rot),
            ),
        }
    }

    /// Pixel of a world point.
    pub fn project_world(&self, p: &Vector3<f64>) -> Option<(f64, f64)> {
        self.intrinsics
            .project(&self.pose.inverse_transform_point(&Point3::from(*p)).coords)
    }
}

/// Lighting and background of a scene.
#[derive(Clone, Debug)]
pub struct Look {
    /// Direction *toward* the light, world frame.
    pub light: Vector3<f64>,
    /// Ambient share of the lighting, 0..1.
    pub ambient: f64,
    /// Colour of the ground plane z = 0 (None: no ground).
    pub ground: Option<[f64; 3]>,
    /// Checker size of the ground, metres (0 = plain).
    pub checker: f64,
    /// Background colour at the top and at the bottom of the image.
    pub sky: ([f64; 3], [f64; 3]),
}

/// A mesh to draw with one colour (components 0..1).
pub struct Drawable<'a> {
    /// Mesh in world coordinates.
    pub mesh: &'a Mesh,
    /// Base colour.
    pub colour: [f64; 3],
}

fn to_rgb(c: [f64; 3]) -> Rgb<u8> {
    Rgb(c.map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8))
}

/// Renders the scene into an image.
pub fn render(camera: &Camera, look: &Look, items: &[Drawable]) -> RgbImage {
    let k = camera.intrinsics;
    let (w, h) = (k.width as usize, k.height as usize);
    let mut img = RgbImage::new(k.width, k.height);
    let mut depth = vec![f64::INFINITY; w * h];
    let light = look.light.normalize();
    // Background: sky gradient, then the ground plane by ray casting.
    for y in 0..h {
        for x in 0..w {
            let t = y as f64 / h.max(1) as f64;
            let mut c = [0.0; 3];
            for i in 0..3 {
                c[i] = look.sky.0[i] * (1.0 - t) + look.sky.1[i] * t;
            }
            if let Some(g) = look.ground {
                let dir_cam = Vector3::new(
                    (x as f64 + 0.5 - k.cx) / k.fx,
                    (y as f64 + 0.5 - k.cy) / k.fy,
                    1.0,
                );
                let dir = camera.pose.rotation * dir_cam;
                let o = camera.pose.translation.vector;
                if dir.z < -1e-9 {
                    let s = -o.z / dir.z;
                    let p = o + dir * s;
                    let chk = if look.checker > 0.0
                        && ((p.x / look.checker).floor() + (p.y / look.checker).floor()) as i64 % 2
                            == 0
                    {
                        0.9
                    } else {
                        1.0
                    };
                    let shade = look.ambient + (1.0 - look.ambient) * light.z.max(0.0);
                    let fog = (-s / 4.0).exp();
                    for i in 0..3 {
                        c[i] = g[i] * chk * shade * fog + c[i] * (1.0 - fog);
                    }
                    depth[y * w + x] = (dir_cam * s).z;
                }
            }
            img.put_pixel(x as u32, y as u32, to_rgb(c));
        }
    }
    draw(camera, look, items, &mut img, &mut depth, 1.0);
    img
}

/// Renders the scene over an existing image (e.g. a dataset's real photo) from `camera`, blending
/// each mesh pixel with weight `alpha` (1 = opaque); the image's size must match the intrinsics.
pub fn render_over(
    camera: &Camera,
    look: &Look,
    items: &[Drawable],
    background: &RgbImage,
    alpha: f64,
) -> RgbImage {
    let k = camera.intrinsics;
    let mut img = background.clone();
    if img.width() != k.width || img.height() != k.height {
        img = image::imageops::resize(
            &img,
            k.width,
            k.height,
            image::imageops::FilterType::Triangle,
        );
    }
    let mut depth = vec![f64::INFINITY; k.width as usize * k.height as usize];
    draw(
        camera,
        look,
        items,
        &mut img,
        &mut depth,
        alpha.clamp(0.0, 1.0),
    );
    img
}

/// Z-buffered, shaded triangles of every item into `img`, blended with weight `alpha`.
fn draw(
    camera: &Camera,
    look: &Look,
    items: &[Drawable],
    img: &mut RgbImage,
    depth: &mut [f64],
    alpha: f64,
) {
    let k = camera.intrinsics;
    let (w, h) = (k.width as usize, k.height as usize);
    let inv = camera.pose.inverse();
    let light = look.light.normalize();
    for item in items {
        let m = item.mesh;
        let cam: Vec<Vector3<f64>> = m
            .vertices
            .iter()
            .map(|v| inv.transform_point(&Point3::from(*v)).coords)
            .collect();
        let mut normals = vec![Vector3::zeros(); m.vertices.len()];
        for f in &m.faces {
            let (a, b, c) = (
                m.vertices[f[0] as usize],
                m.vertices[f[1] as usize],
                m.vertices[f[2] as usize],
            );
            let n = (b - a).cross(&(c - a));
            for &i in f {
                normals[i as usize] += n;
            }
        }
        let shade: Vec<f64> = normals
            .iter()
            .map(|n| {
                let n = if n.norm() > 0.0 { n.normalize() } else { *n };
                look.ambient + (1.0 - look.ambient) * n.dot(&light).max(0.0)
            })
            .collect();
        for f in &m.faces {
            let p = [cam[f[0] as usize], cam[f[1] as usize], cam[f[2] as usize]];
            if p.iter().any(|q| q.z < 0.01) {
                continue;
            }
            // Back-face culling in camera space (meshes are closed and outward-facing).
            if (p[1] - p[0]).cross(&(p[2] - p[0])).dot(&p[0]) >= 0.0 {
                continue;
            }
            let s: Vec<(f64, f64)> = p
                .iter()
                .map(|q| (k.fx * q.x / q.z + k.cx, k.fy * q.y / q.z + k.cy))
                .collect();
            let area =
                (s[1].0 - s[0].0) * (s[2].1 - s[0].1) - (s[2].0 - s[0].0) * (s[1].1 - s[0].1);
            if area.abs() < 1e-12 {
                continue;
            }
            let x0 = s
                .iter()
                .map(|q| q.0)
                .fold(f64::INFINITY, f64::min)
                .floor()
                .max(0.0) as usize;
            let x1 = s
                .iter()
                .map(|q| q.0)
                .fold(f64::NEG_INFINITY, f64::max)
                .ceil()
                .min(w as f64 - 1.0);
            let y0 = s
                .iter()
                .map(|q| q.1)
                .fold(f64::INFINITY, f64::min)
                .floor()
                .max(0.0) as usize;
            let y1 = s
                .iter()
                .map(|q| q.1)
                .fold(f64::NEG_INFINITY, f64::max)
                .ceil()
                .min(h as f64 - 1.0);
            if x1 < 0.0 || y1 < 0.0 {
                continue;
            }
            let sh = [
                shade[f[0] as usize],
                shade[f[1] as usize],
                shade[f[2] as usize],
            ];
            for y in y0..=(y1 as usize) {
                for x in x0..=(x1 as usize) {
                    let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                    let l1 = ((px - s[0].0) * (s[2].1 - s[0].1)
                        - (s[2].0 - s[0].0) * (py - s[0].1))
                        / area;
                    let l2 = ((s[1].0 - s[0].0) * (py - s[0].1)
                        - (px - s[0].0) * (s[1].1 - s[0].1))
                        / area;
                    let l0 = 1.0 - l1 - l2;
                    if l0 < 0.0 || l1 < 0.0 || l2 < 0.0 {
                        continue;
                    }
                    // Perspective-correct depth: interpolate 1/z.
                    let inv_z = l0 / p[0].z + l1 / p[1].z + l2 / p[2].z;
                    let z = 1.0 / inv_z;
                    if z >= depth[y * w + x] {
                        continue;
                    }
                    depth[y * w + x] = z;
                    let lit = (l0 / p[0].z * sh[0] + l1 / p[1].z * sh[1] + l2 / p[2].z * sh[2]) * z;
                    let c = item.colour.map(|c| c * lit);
                    let px = img.get_pixel_mut(x as u32, y as u32);
                    let under = px.0.map(|b| b as f64 / 255.0);
                    *px = to_rgb(std::array::from_fn(|i| {
                        c[i] * alpha + under[i] * (1.0 - alpha)
                    }));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::tube::lathe;

    #[test]
    fn renders_an_object_where_it_projects_and_is_deterministic() {
        let k = Intrinsics::from_fov(64, 48, 1.0);
        let cam = Camera::look_at(
            k,
            Vector3::new(0.0, -0.5, 0.3),
            Vector3::new(0.0, 0.0, 0.05),
            Vector3::z(),
        );
        let cup = lathe(&[(0.04, 0.0), (0.04, 0.1)], 16, (0.005, 0.005));
        let look = Look {
            light: Vector3::new(0.3, -0.5, 1.0),
            ambient: 0.3,
            ground: Some([0.5, 0.5, 0.5]),
            checker: 0.05,
            sky: ([0.9; 3], [0.7; 3]),
        };
        let red = [0.9, 0.1, 0.1];
        let img = render(
            &cam,
            &look,
            &[Drawable {
                mesh: &cup,
                colour: red,
            }],
        );
        let (u, v) = cam.project_world(&Vector3::new(0.0, 0.0, 0.05)).unwrap();
        let px = img.get_pixel(u as u32, v as u32).0.map(u32::from);
        assert!(
            px[0] > 2 * px[1] && px[0] > 60,
            "the cup's red at its projected centre: {px:?}"
        );
        let corner = img.get_pixel(0, 0).0.map(u32::from);
        assert!(
            corner[0] < corner[1] + 10,
            "no red in the sky corner: {corner:?}"
        );
        assert_eq!(
            img,
            render(
                &cam,
                &look,
                &[Drawable {
                    mesh: &cup,
                    colour: red
                }]
            )
        );
    }
}
