//! Closed tubes: a polyline of cross-sections with rounded end caps, the one primitive the built-in
//! hand and the synthetic objects are made of (a lathe is a straight tube, a box a squarish one).
//!
//! Every tube is a closed, genus-0 2-manifold with outward-facing counter-clockwise triangles.

use super::mesh::Mesh;
use nalgebra::Vector3;
use std::f64::consts::{FRAC_PI_3, FRAC_PI_6, TAU};

type V3 = Vector3<f64>;

/// One cross-section.
#[derive(Clone, Debug)]
pub struct Station {
    /// Centre, metres.
    pub c: V3,
    /// Half-extent along the side axis (perpendicular to the tube and to `up`), metres.
    pub a: f64,
    /// Half-extent along the `up` axis, metres.
    pub b: f64,
}

/// A tube to build.
#[derive(Clone, Debug)]
pub struct TubeSpec {
    /// Cross-sections along the tube (at least two, distinct consecutive centres).
    pub stations: Vec<Station>,
    /// Vertices per ring; a multiple of 4 keeps rings symmetric, so a ring's centroid is its centre.
    pub ring: usize,
    /// Superellipse exponent of the cross-section (2 = ellipse, larger = squarer).
    pub exponent: f64,
    /// Length of the rounded caps at the start and the end, metres (0 = flat).
    pub caps: (f64, f64),
    /// Direction the `b` half-extent points along (projected off the tube's tangent).
    pub up: V3,
}

/// A built tube with what skinning and shape blending need per vertex.
#[derive(Clone, Debug)]
pub struct Tube {
    /// The closed mesh (one component).
    pub mesh: Mesh,
    /// Per vertex: arc length along the station polyline (negative on the start cap).
    pub arc: Vec<f64>,
    /// Per vertex: the centre of the cross-section it belongs to.
    pub axis: Vec<V3>,
    /// Per station: the vertex ids of its ring.
    pub station_rings: Vec<std::ops::Range<usize>>,
    /// Vertex id of the end pole (the tip of a finger).
    pub end_pole: usize,
    /// Tangent at the end.
    pub end_tangent: V3,
}

/// Builds a tube. Panics only on a spec with fewer than two stations (a programming error).
pub fn tube(spec: &TubeSpec) -> Tube {
    let st = &spec.stations;
    assert!(st.len() >= 2, "a tube needs at least two stations");
    let mut arc_at = vec![0.0];
    for i in 1..st.len() {
        arc_at.push(arc_at[i - 1] + (st[i].c - st[i - 1].c).norm());
    }
    let tangent = |i: usize| -> V3 {
        let (a, b) = if i == 0 {
            (0, 1)
        } else if i == st.len() - 1 {
            (i - 1, i)
        } else {
            (i - 1, i + 1)
        };
        (st[b].c - st[a].c).normalize()
    };
    let frame = |t: V3| -> (V3, V3) {
        let mut n = spec.up - t * t.dot(&spec.up);
        if n.norm() < 1e-9 {
            n = if t.x.abs() < 0.9 { V3::x() } else { V3::y() };
            n -= t * t.dot(&n);
        }
        let n = n.normalize();
        (n.cross(&t), n) // e1 x e2 = t, so (ring direction) x (tube direction) points outward
    };
    let e = 2.0 / spec.exponent;
    let section = |th: f64| -> (f64, f64) {
        let (c, s) = (th.cos(), th.sin());
        (c.signum() * c.abs().powf(e), s.signum() * s.abs().powf(e))
    };
    struct Ring {
        c: V3,
        e1: V3,
        e2: V3,
        a: f64,
        b: f64,
        s: f64,
        axis: V3,
    }
    let mut rings = Vec::new();
    let t0 = tangent(0);
    let last = st.len() - 1;
    let tl = tangent(last);
    let cap = [FRAC_PI_3, FRAC_PI_6];
    let (e1, e2) = frame(t0);
    for &phi in &cap {
        let k = phi.cos();
        let off = spec.caps.0 * phi.sin();
        rings.push(Ring {
            c: st[0].c - t0 * off,
            e1,
            e2,
            a: st[0].a * k,
            b: st[0].b * k,
            s: -off,
            axis: st[0].c,
        });
    }
    let first_station_ring = rings.len();
    for (i, s) in st.iter().enumerate() {
        let (e1, e2) = frame(tangent(i));
        rings.push(Ring {
            c: s.c,
            e1,
            e2,
            a: s.a,
            b: s.b,
            s: arc_at[i],
            axis: s.c,
        });
    }
    let (e1, e2) = frame(tl);
    for &phi in cap.iter().rev() {
        let k = phi.cos();
        let off = spec.caps.1 * phi.sin();
        rings.push(Ring {
            c: st[last].c + tl * off,
            e1,
            e2,
            a: st[last].a * k,
            b: st[last].b * k,
            s: arc_at[last] + off,
            axis: st[last].c,
        });
    }
    let n = spec.ring;
    let mut mesh = Mesh::default();
    let mut arc = Vec::new();
    let mut axis = Vec::new();
    for r in &rings {
        for k in 0..n {
            let (u, v) = section(TAU * k as f64 / n as f64);
            mesh.vertices
                .push(r.c + r.e1 * (r.a * u) + r.e2 * (r.b * v));
            arc.push(r.s);
            axis.push(r.axis);
        }
    }
    let start_pole = mesh.vertices.len();
    mesh.vertices.push(st[0].c - t0 * spec.caps.0);
    arc.push(-spec.caps.0);
    axis.push(st[0].c);
    let end_pole = mesh.vertices.len();
    mesh.vertices.push(st[last].c + tl * spec.caps.1);
    arc.push(arc_at[last] + spec.caps.1);
    axis.push(st[last].c);
    let idx = |ri: usize, k: usize| (ri * n + k % n) as u32;
    for ri in 0..rings.len() - 1 {
        for k in 0..n {
            mesh.faces
                .push([idx(ri, k), idx(ri, k + 1), idx(ri + 1, k)]);
            mesh.faces
                .push([idx(ri, k + 1), idx(ri + 1, k + 1), idx(ri + 1, k)]);
        }
    }
    let lr = rings.len() - 1;
    for k in 0..n {
        mesh.faces
            .push([idx(0, k), start_pole as u32, idx(0, k + 1)]);
        mesh.faces
            .push([idx(lr, k), idx(lr, k + 1), end_pole as u32]);
    }
    mesh.components = std::iter::once(0..mesh.faces.len()).collect();
    let station_rings = (0..st.len())
        .map(|i| (first_station_ring + i) * n..(first_station_ring + i + 1) * n)
        .collect();
    Tube {
        mesh,
        arc,
        axis,
        station_rings,
        end_pole,
        end_tangent: tl,
    }
}

/// A solid of revolution about +z: `profile` is `(radius, z)` from bottom to top, with rounded
/// ends. The profile is lifted by the bottom cap's length so the lowest point is at the first z
/// (an object modelled from z = 0 rests on the table); the top cap adds its length above.
pub fn lathe(profile: &[(f64, f64)], ring: usize, caps: (f64, f64)) -> Mesh {
    let stations = profile
        .iter()
        .map(|&(r, z)| Station {
            c: V3::new(0.0, 0.0, z + caps.0),
            a: r,
            b: r,
        })
        .collect();
    tube(&TubeSpec {
        stations,
        ring,
        exponent: 2.0,
        caps,
        up: V3::y(),
    })
    .mesh
}

/// A box-like solid from `from` to `to` (centres of the end faces) with the given half-extents
/// (`a` across, `b` along `up`), squarish cross-section and slightly rounded ends.
pub fn slab(from: V3, to: V3, a: f64, b: f64, up: V3, segments: usize) -> Mesh {
    let stations = (0..=segments)
        .map(|i| Station {
            c: from.lerp(&to, i as f64 / segments as f64),
            a,
            b,
        })
        .collect();
    let cap = b.min(a) * 0.3;
    tube(&TubeSpec {
        stations,
        ring: 16,
        exponent: 8.0,
        caps: (cap, cap),
        up,
    })
    .mesh
}
