//! A random but structurally valid MANO pickle, for tests (the real files are licence-restricted).
//!
//! The bytes follow what Python 2's `cPickle` protocol 2 writes for the official files: numpy arrays
//! through `numpy.core.multiarray._reconstruct` with their data as a binary `str`, `J_regressor` as a
//! `scipy.sparse.csc.csc_matrix` built by `copy_reg._reconstructor`, `shapedirs` as a chumpy `Ch`
//! wrapping its array, and string fields `bs_style` / `bs_type`. The arrays are random: the result
//! is a valid hand model in shape, not a hand.

use super::PARENTS;
use crate::motion::HAND_JOINTS;
use std::path::Path;

struct W(Vec<u8>);

impl W {
    fn op(&mut self, b: &[u8]) {
        self.0.extend_from_slice(b);
    }
    fn global(&mut self, module: &str, name: &str) {
        self.op(format!("c{module}\n{name}\n").as_bytes());
    }
    fn short_str(&mut self, s: &str) {
        self.op(b"U");
        self.0.push(s.len() as u8);
        self.op(s.as_bytes());
    }
    fn int(&mut self, i: i32) {
        self.op(b"J");
        self.op(&i.to_le_bytes());
    }
    fn tuple_of_ints(&mut self, v: &[usize]) {
        self.op(b"(");
        for &x in v {
            self.int(x as i32);
        }
        self.op(b"t");
    }
    /// A numpy array of dtype `code` ("f8" or "i8") from f64 values.
    fn ndarray(&mut self, shape: &[usize], code: &str, data: &[f64]) {
        self.global("numpy.core.multiarray", "_reconstruct");
        self.global("numpy", "ndarray");
        self.op(b"K\x00\x85");
        self.short_str("b");
        self.op(b"\x87R");
        self.op(b"(K\x01");
        self.tuple_of_ints(shape);
        self.global("numpy", "dtype");
        self.short_str(code);
        self.op(b"K\x00K\x01\x87R");
        self.op(b"(K\x03");
        self.short_str("<");
        self.op(b"NNN");
        self.int(-1);
        self.int(-1);
        self.op(b"K\x00tb");
        self.op(b"\x89"); // not Fortran order
        let bytes: Vec<u8> = match code {
            "i8" => data
                .iter()
                .flat_map(|x| (*x as i64).to_le_bytes())
                .collect(),
            _ => data.iter().flat_map(|x| x.to_le_bytes()).collect(),
        };
        self.op(b"T");
        self.op(&(bytes.len() as u32).to_le_bytes());
        self.op(&bytes);
        self.op(b"tb");
    }
    fn object_with_state(&mut self, module: &str, class: &str, entries: impl FnOnce(&mut W)) {
        self.global("copy_reg", "_reconstructor");
        self.op(b"(");
        self.global(module, class);
        self.global("__builtin__", "object");
        self.op(b"NtR");
        self.op(b"}(");
        entries(self);
        self.op(b"ub");
    }
}

/// A small deterministic generator (splitmix64), so the file depends only on the seed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// The bytes of a fake MANO pickle with 778 vertices, derived from `seed`.
pub fn fake_mano_pickle(seed: u64) -> Vec<u8> {
    let v = super::mano::MANO_VERTICES;
    let mut r = Rng(seed);
    let mut w = W(b"\x80\x02}(".to_vec());
    let template: Vec<f64> = (0..v * 3).map(|_| (r.next() - 0.5) * 0.1).collect();
    w.short_str("v_template");
    w.ndarray(&[v, 3], "f8", &template);
    w.short_str("shapedirs");
    let sd: Vec<f64> = (0..v * 3 * 10).map(|_| (r.next() - 0.5) * 2e-3).collect();
    w.object_with_state("chumpy.ch", "Ch", |w| {
        w.short_str("x");
        w.ndarray(&[v, 3, 10], "f8", &sd);
    });
    w.short_str("posedirs");
    let pd: Vec<f64> = (0..v * 3 * 135).map(|_| (r.next() - 0.5) * 2e-3).collect();
    w.ndarray(&[v, 3, 135], "f8", &pd);
    // Sparse regressor: each joint averages 8 vertices with random positive weights.
    let mut cols: Vec<Vec<(usize, f64)>> = vec![Vec::new(); v];
    for j in 0..HAND_JOINTS {
        let ws: Vec<f64> = (0..8).map(|_| r.next() + 0.1).collect();
        let s: f64 = ws.iter().sum();
        for (k, wk) in ws.iter().enumerate() {
            cols[(j * 41 + k * 7) % v].push((j, wk / s));
        }
    }
    let (mut data, mut indices, mut indptr) = (vec![], vec![], vec![0.0]);
    for c in &cols {
        for &(row, x) in c {
            data.push(x);
            indices.push(row as f64);
        }
        indptr.push(data.len() as f64);
    }
    w.short_str("J_regressor");
    w.object_with_state("scipy.sparse.csc", "csc_matrix", |w| {
        w.short_str("_shape");
        w.tuple_of_ints(&[HAND_JOINTS, v]);
        w.short_str("maxprint");
        w.int(50);
        w.short_str("indices");
        w.ndarray(&[indices.len()], "i8", &indices);
        w.short_str("indptr");
        w.ndarray(&[indptr.len()], "i8", &indptr);
        w.short_str("data");
        w.ndarray(&[data.len()], "f8", &data);
    });
    let mut weights = Vec::with_capacity(v * HAND_JOINTS);
    for _ in 0..v {
        let row: Vec<f64> = (0..HAND_JOINTS).map(|_| r.next().powi(4)).collect();
        let s: f64 = row.iter().sum();
        weights.extend(row.iter().map(|x| x / s));
    }
    w.short_str("weights");
    w.ndarray(&[v, HAND_JOINTS], "f8", &weights);
    let mut kt: Vec<f64> = PARENTS.iter().map(|&p| p as f64).collect();
    kt[0] = 4294967295.0;
    kt.extend((0..HAND_JOINTS).map(|j| j as f64));
    w.short_str("kintree_table");
    w.ndarray(&[2, HAND_JOINTS], "i8", &kt);
    let faces: Vec<f64> = (0..1538 * 3)
        .map(|i| ((i * 7919 + seed as usize) % v) as f64)
        .collect();
    w.short_str("f");
    w.ndarray(&[1538, 3], "i8", &faces);
    let hm: Vec<f64> = (0..45).map(|_| (r.next() - 0.5) * 0.4).collect();
    w.short_str("hands_mean");
    w.ndarray(&[45], "f8", &hm);
    let hc: Vec<f64> = (0..45 * 45).map(|_| r.next() - 0.5).collect();
    w.short_str("hands_components");
    w.ndarray(&[45, 45], "f8", &hc);
    w.short_str("bs_style");
    w.short_str("lbs");
    w.short_str("bs_type");
    w.short_str("lrotmin");
    w.op(b"u.");
    w.0
}

/// Writes [`fake_mano_pickle`] to `path`.
pub fn write_fake_mano_pickle(path: &Path, seed: u64) -> std::io::Result<()> {
    crate::util::write_atomic(path, &fake_mano_pickle(seed))
}
