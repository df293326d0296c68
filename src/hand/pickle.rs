//! Reading Python pickles of numpy arrays and scipy sparse matrices, without running Python.
//!
//! `repugnant-pickle` parses the opcode stream (protocols 0-5), [`super::pickle_vm`] runs it into
//! an arena of shared nodes (a memo reference is an index, never a copy), and this module
//! converts the arena into values, each node once, within [`MAX_DECODED_BYTES`]. It interprets the few constructors a MANO file uses: `numpy.core.multiarray._reconstruct`
//! (+ `numpy.dtype`), `numpy._core.numeric._frombuffer` (protocol 5), `_codecs.encode` (Python 3
//! writing Python 2 byte strings), `copy_reg._reconstructor` / `NEWOBJ` objects with a state dict
//! (scipy's `csc_matrix`, chumpy's `Ch`), and plain dicts, lists, tuples and scalars.

use super::pickle_vm::{Id, Machine, Node};
use repugnant_pickle::ops::PickleOp;
use std::rc::Rc;

/// A numeric n-dimensional array, row-major, converted to f64.
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    /// Dimensions.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f64>,
}

/// A decoded Python value. Containers, strings and arrays are reference-counted: a value the
/// pickle refers to many times (its memo) is decoded once and shared, as in Python.
#[derive(Clone, Debug, PartialEq)]
pub enum Py {
    /// `None`.
    None,
    /// A bool.
    Bool(bool),
    /// An int.
    Int(i64),
    /// A float.
    Float(f64),
    /// A text string.
    Str(Rc<str>),
    /// A byte string (or a Python 2 `str` that is not UTF-8).
    Bytes(Rc<[u8]>),
    /// A list, tuple or set.
    List(Rc<Vec<Py>>),
    /// A dict with its entries in file order.
    Dict(Rc<Vec<(Py, Py)>>),
    /// A numpy array.
    Array(Rc<NdArray>),
    /// Any other object: its class and the state it was built with.
    Object {
        /// `module.Class`.
        class: Rc<str>,
        /// The `BUILD` state (often a dict of attributes).
        state: Option<Rc<Py>>,
    },
}

impl Py {
    /// Looks up a string key in a dict.
    pub fn get(&self, key: &str) -> Option<&Py> {
        match self {
            Py::Dict(items) => items
                .iter()
                .find(|(k, _)| k.as_str() == Some(key))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    /// The text of a `Str` (or of UTF-8 `Bytes`).
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Py::Str(s) => Some(s.as_ref()),
            Py::Bytes(b) => std::str::from_utf8(b).ok(),
            _ => None,
        }
    }

    /// A short description of the value's kind, for error messages.
    pub fn kind(&self) -> String {
        match self {
            Py::None => "None".into(),
            Py::Bool(_) => "bool".into(),
            Py::Int(_) => "int".into(),
            Py::Float(_) => "float".into(),
            Py::Str(_) => "str".into(),
            Py::Bytes(_) => "bytes".into(),
            Py::List(_) => "list".into(),
            Py::Dict(_) => "dict".into(),
            Py::Array(a) => format!("ndarray{:?}", a.shape),
            Py::Object { class, .. } => format!("object of class {class}"),
        }
    }

    fn object(class: &str, state: Option<Py>) -> Py {
        Py::Object {
            class: class.into(),
            state: state.map(Rc::new),
        }
    }
}

/// The most a pickle may decode to (values, strings and array data, each counted once however
/// often the file refers to it): a MANO file decodes to about 10 MB, so 256 MiB is far beyond
/// any real model and well within memory.
pub const MAX_DECODED_BYTES: usize = 256 << 20;

/// Nesting deeper than this is refused (a MANO file nests 4 levels).
const MAX_DEPTH: usize = 64;

/// Decodes a pickle byte stream into a [`Py`] value. Memory and time are linear in the file's
/// size and capped by [`MAX_DECODED_BYTES`], whatever the stream refers to how often.
pub fn decode(bytes: &[u8]) -> Result<Py, String> {
    let (_, ops) = repugnant_pickle::parse_ops::<nom::error::Error<&[u8]>>(bytes).map_err(|e| {
        format!(
            "not a pickle stream ({})",
            format!("{e:?}").chars().take(120).collect::<String>()
        )
    })?;
    let machine = super::pickle_vm::run(&ops).map_err(|e| format!("malformed pickle: {e}"))?;
    let mut c = Converter {
        m: &machine,
        done: vec![None; machine.nodes.len()],
        busy: vec![false; machine.nodes.len()],
        left: MAX_DECODED_BYTES,
    };
    c.get(machine.root, 0)
}

/// Converts arena nodes into values, each node once (then shared), within a byte budget.
struct Converter<'m, 'a> {
    m: &'m Machine<'a>,
    done: Vec<Option<Py>>,
    busy: Vec<bool>,
    left: usize,
}

impl Converter<'_, '_> {
    fn charge(&mut self, bytes: usize) -> Result<(), String> {
        self.left = self.left.checked_sub(bytes).ok_or_else(|| {
            format!(
                "the pickle decodes to more than {} MiB (a memo-reference bomb or not a MANO file)",
                MAX_DECODED_BYTES >> 20
            )
        })?;
        Ok(())
    }

    fn get(&mut self, id: Id, depth: usize) -> Result<Py, String> {
        if let Some(v) = &self.done[id] {
            return Ok(v.clone());
        }
        if self.busy[id] {
            return Err("recursive structure (a container that contains itself)".into());
        }
        if depth > MAX_DEPTH {
            return Err("pickle nesting is too deep".into());
        }
        self.busy[id] = true;
        let v = self.node(id, depth)?;
        self.busy[id] = false;
        self.done[id] = Some(v.clone());
        Ok(v)
    }

    fn all(&mut self, ids: &[Id], depth: usize) -> Result<Vec<Py>, String> {
        self.charge(ids.len() * std::mem::size_of::<Py>())?;
        ids.iter().map(|&i| self.get(i, depth + 1)).collect()
    }

    fn node(&mut self, id: Id, depth: usize) -> Result<Py, String> {
        self.charge(std::mem::size_of::<Py>())?;
        let m = self.m;
        Ok(match &m.nodes[id] {
            Node::Scalar(op) => self.scalar(op)?,
            Node::Seq(items) => Py::List(Rc::new(self.all(items, depth)?)),
            Node::Dict(items) => Py::Dict(Rc::new(self.entries(items, depth)?)),
            Node::Global(name) => Py::object(name, None),
            Node::Call {
                func,
                args,
                new,
                state,
                items,
            } => {
                let name = match &m.nodes[*func] {
                    Node::Global(n) => n.clone(),
                    _ => "<unknown callable>".to_string(),
                };
                let args = self.all(args, depth)?;
                let mut v = if *new {
                    Py::object(&name, None)
                } else {
                    self.reduce(&name, &args)?
                };
                if !items.is_empty() {
                    let more = self.entries(items, depth)?;
                    v = match v {
                        Py::Dict(d) => Py::Dict(Rc::new(d.iter().cloned().chain(more).collect())),
                        other => return Err(format!("SETITEM on a {}", other.kind())),
                    };
                }
                match state {
                    Some(s) => {
                        let s = self.get(*s, depth + 1)?;
                        self.build(v, s)?
                    }
                    None => v,
                }
            }
        })
    }

    fn entries(&mut self, items: &[(Id, Id)], depth: usize) -> Result<Vec<(Py, Py)>, String> {
        self.charge(items.len() * 2 * std::mem::size_of::<Py>())?;
        items
            .iter()
            .map(|&(k, v)| {
                let key = self.get(k, depth + 1)?;
                let value = self.get(v, depth + 1).map_err(|e| match key.as_str() {
                    Some(name) => format!("field '{name}': {e}"),
                    None => e,
                })?;
                Ok((key, value))
            })
            .collect()
    }

    fn scalar(&mut self, op: &PickleOp) -> Result<Py, String> {
        use PickleOp as P;
        let int = |s: &str| {
            s.trim()
                .trim_end_matches('L')
                .parse::<i64>()
                .map(Py::Int)
                .map_err(|_| format!("bad or over-long int literal '{}'", short(s)))
        };
        let text = |s: &str| -> Py { Py::Str(s.into()) };
        let bytes = |b: &[u8]| -> Py { Py::Bytes(b.into()) };
        let len = match op {
            P::STRING(s) | P::UNICODE(s) | P::BINUNICODE(s) | P::SHORT_BINUNICODE(s) => s.len(),
            P::BINUNICODE8(s) => s.len(),
            P::BINSTRING(b) | P::SHORT_BINSTRING(b) | P::BINBYTES(b) | P::SHORT_BINBYTES(b) => {
                b.len()
            }
            P::BINBYTES8(b) | P::BYTEARRAY8(b) => b.len(),
            _ => 0,
        };
        self.charge(len)?;
        Ok(match op {
            P::NONE => Py::None,
            P::NEWTRUE => Py::Bool(true),
            P::NEWFALSE => Py::Bool(false),
            P::INT(s) if s.trim() == "01" => Py::Bool(true),
            P::INT(s) if s.trim() == "00" => Py::Bool(false),
            P::INT(s) | P::LONG(s) => int(s)?,
            P::BININT(i) => Py::Int(*i as i64),
            P::BININT1(i) => Py::Int(*i as i64),
            P::BININT2(i) => Py::Int(*i as i64),
            P::LONG1(b) | P::LONG4(b) => Py::Int(long_le(b)?),
            P::FLOAT(s) => Py::Float(
                s.trim()
                    .parse()
                    .map_err(|_| format!("bad float literal '{}'", short(s)))?,
            ),
            P::BINFLOAT(f) => Py::Float(*f),
            P::STRING(s) => text(s.trim().trim_matches(|c| c == '\'' || c == '"')),
            P::UNICODE(s) | P::BINUNICODE(s) | P::SHORT_BINUNICODE(s) | P::BINUNICODE8(s) => {
                text(s)
            }
            P::BINSTRING(b) | P::SHORT_BINSTRING(b) => match std::str::from_utf8(b) {
                Ok(s) => text(s),
                Err(_) => bytes(b),
            },
            P::BINBYTES(b) | P::SHORT_BINBYTES(b) | P::BINBYTES8(b) | P::BYTEARRAY8(b) => bytes(b),
            other => return Err(format!("unsupported pickle opcode {other:?}")),
        })
    }

    /// `callable(*args)` for the callables a MANO pickle uses.
    fn reduce(&mut self, name: &str, args: &[Py]) -> Result<Py, String> {
        match name {
            "numpy.core.multiarray._reconstruct" | "numpy._core.multiarray._reconstruct" => {
                Ok(Py::object("numpy.ndarray", None))
            }
            "numpy.dtype" => {
                let descr = args.first().and_then(|d| d.as_str().map(str::to_string));
                Ok(Py::object(
                    "numpy.dtype",
                    Some(Py::Str(
                        descr.ok_or("numpy.dtype without a type code")?.into(),
                    )),
                ))
            }
            "_codecs.encode" => {
                // Python 3 writes a Python 2 byte string as encode(text, 'latin1'): one char per
                // byte.
                match args.first() {
                    Some(Py::Str(s)) => {
                        self.charge(s.len())?;
                        s.chars()
                            .map(|c| {
                                u8::try_from(c as u32).map_err(|_| {
                                    "non-latin1 character in an encoded byte string".to_string()
                                })
                            })
                            .collect::<Result<Vec<u8>, _>>()
                            .map(|b| Py::Bytes(b.into()))
                    }
                    _ => Err("_codecs.encode without a string".into()),
                }
            }
            "numpy.core.numeric._frombuffer" | "numpy._core.numeric._frombuffer" => {
                let (buf, dtype, shape, order) = match args {
                    [b, d, s, o] => (b, d, s, o),
                    _ => return Err("numpy _frombuffer with unexpected arguments".into()),
                };
                let fortran = order.as_str() == Some("F");
                self.array_from_parts(dtype, shape, fortran, buf)
            }
            "copy_reg._reconstructor" | "copyreg._reconstructor" => {
                let class = match args.first() {
                    Some(Py::Object { class, .. }) => class.to_string(),
                    _ => "<unknown class>".to_string(),
                };
                Ok(Py::object(&class, None))
            }
            "collections.OrderedDict" => Ok(Py::Dict(Rc::new(vec![]))),
            "__builtin__.set" | "builtins.set" | "__builtin__.frozenset" | "builtins.frozenset" => {
                Ok(match args.first() {
                    Some(l @ Py::List(_)) => l.clone(),
                    _ => Py::List(Rc::new(vec![])),
                })
            }
            other => Ok(Py::object(other, None)),
        }
    }

    /// `BUILD`: sets an object's state; for ndarrays and dtypes the state holds the data.
    fn build(&mut self, t: Py, s: Py) -> Result<Py, String> {
        match t {
            Py::Object { class, .. } if &*class == "numpy.ndarray" => self.ndarray_from_state(&s),
            Py::Object {
                class,
                state: Some(descr),
            } if &*class == "numpy.dtype" => {
                // State (version, byte order, ...): keep the byte order with the type code.
                let order = match &s {
                    Py::List(items) => items
                        .get(1)
                        .and_then(|o| o.as_str())
                        .unwrap_or("|")
                        .to_string(),
                    _ => "|".into(),
                };
                Ok(Py::Object {
                    class,
                    state: Some(Rc::new(Py::List(Rc::new(vec![
                        (*descr).clone(),
                        Py::Str(order.into()),
                    ])))),
                })
            }
            Py::Object { class, .. } => Ok(Py::Object {
                class,
                state: Some(Rc::new(s)),
            }),
            Py::Dict(d) => Ok(match s {
                Py::Dict(more) => Py::Dict(Rc::new(d.iter().chain(more.iter()).cloned().collect())),
                _ => Py::Dict(d),
            }),
            other => Ok(other),
        }
    }

    fn ndarray_from_state(&mut self, s: &Py) -> Result<Py, String> {
        // (version, shape, dtype, is_fortran, raw data)
        let items = match s {
            Py::List(items) if items.len() == 5 => items,
            _ => {
                return Err(format!(
                    "numpy array state is a {}, expected a 5-tuple",
                    s.kind()
                ));
            }
        };
        let fortran = matches!(items[3], Py::Bool(true) | Py::Int(1));
        self.array_from_parts(&items[2], &items[1], fortran, &items[4])
    }

    fn array_from_parts(
        &mut self,
        dtype: &Py,
        shape: &Py,
        fortran: bool,
        raw: &Py,
    ) -> Result<Py, String> {
        let a = array_from_parts(dtype, shape, fortran, raw, |n| self.charge(n))?;
        Ok(Py::Array(Rc::new(a)))
    }
}

fn short(s: &str) -> String {
    s.chars().take(40).collect()
}

/// A `LONG1`/`LONG4` payload: little-endian two's complement; more than 64 bits is refused.
fn long_le(b: &[u8]) -> Result<i64, String> {
    if b.is_empty() {
        return Ok(0);
    }
    let neg = b[b.len() - 1] & 0x80 != 0;
    let fill = if neg { 0xff } else { 0 };
    if b.len() > 8 && b[8..].iter().any(|&x| x != fill) {
        return Err(format!(
            "an integer of {} bytes does not fit in 64 bits",
            b.len()
        ));
    }
    let mut w = [fill; 8];
    let n = b.len().min(8);
    w[..n].copy_from_slice(&b[..n]);
    Ok(i64::from_le_bytes(w))
}

/// An array from its dtype, shape, order and raw bytes; `charge` is told the decoded size
/// before anything is allocated.
fn array_from_parts(
    dtype: &Py,
    shape: &Py,
    fortran: bool,
    raw: &Py,
    mut charge: impl FnMut(usize) -> Result<(), String>,
) -> Result<NdArray, String> {
    let shape: Vec<usize> = match shape {
        Py::List(d) => d
            .iter()
            .map(|x| match x {
                Py::Int(i) if *i >= 0 => Ok(*i as usize),
                other => Err(format!("bad array dimension {}", other.kind())),
            })
            .collect::<Result<_, _>>()?,
        other => return Err(format!("array shape is a {}", other.kind())),
    };
    let (code, order) = match dtype {
        Py::Object {
            class,
            state: Some(st),
        } if &**class == "numpy.dtype" => match st.as_ref() {
            Py::List(v) if !v.is_empty() => (
                v[0].as_str().unwrap_or("").to_string(),
                v.get(1).and_then(|o| o.as_str()).unwrap_or("|").to_string(),
            ),
            Py::Str(c) => (c.to_string(), "|".to_string()),
            _ => return Err("bad numpy dtype".into()),
        },
        Py::Str(c) => (c.to_string(), "|".to_string()),
        other => return Err(format!("array dtype is a {}", other.kind())),
    };
    let bytes: &[u8] = match raw {
        Py::Bytes(b) => b,
        Py::Str(s) => s.as_bytes(),
        Py::List(_) => {
            return Err(format!(
                "numpy object arrays (dtype {code}) are not supported"
            ));
        }
        other => return Err(format!("array data is a {}", other.kind())),
    };
    let code = code.trim_start_matches(['<', '>', '|', '=']).to_string();
    let big = order == ">";
    let n = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| format!("array shape {shape:?} is too large"))?;
    let width = match code.as_str() {
        "f8" | "i8" | "u8" => 8,
        "f4" | "i4" | "u4" => 4,
        "f2" | "i2" | "u2" => 2,
        "i1" | "u1" | "b1" => 1,
        other => return Err(format!("unsupported numpy dtype '{other}'")),
    };
    if n.checked_mul(width) != Some(bytes.len()) {
        return Err(format!(
            "array of shape {shape:?} and dtype {code} needs {} bytes, found {}",
            n.saturating_mul(width),
            bytes.len()
        ));
    }
    // Decoded values, and a second copy when reordering Fortran data.
    charge(n * 8 * if fortran { 2 } else { 1 })?;
    let mut data = Vec::with_capacity(n);
    for c in bytes.chunks_exact(width) {
        let mut b = [0u8; 8];
        b[..width].copy_from_slice(c);
        if big {
            b[..width].reverse();
        }
        data.push(match code.as_str() {
            "f8" => f64::from_le_bytes(b),
            "f4" => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            "f2" => half_to_f64(u16::from_le_bytes([b[0], b[1]])),
            "i8" => i64::from_le_bytes(b) as f64,
            "u8" => u64::from_le_bytes(b) as f64,
            "i4" => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            "u4" => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            "i2" => i16::from_le_bytes([b[0], b[1]]) as f64,
            "u2" => u16::from_le_bytes([b[0], b[1]]) as f64,
            "i1" => b[0] as i8 as f64,
            _ => b[0] as f64,
        });
    }
    if fortran && shape.len() > 1 {
        data = fortran_to_c(&data, &shape);
    }
    Ok(NdArray { shape, data })
}

fn half_to_f64(h: u16) -> f64 {
    let s = if h >> 15 == 1 { -1.0 } else { 1.0 };
    let e = ((h >> 10) & 0x1f) as i32;
    let m = (h & 0x3ff) as f64;
    match e {
        0 => s * m * 2f64.powi(-24),
        31 => {
            if m == 0.0 {
                s * f64::INFINITY
            } else {
                f64::NAN
            }
        }
        _ => s * (1.0 + m / 1024.0) * 2f64.powi(e - 15),
    }
}

fn fortran_to_c(data: &[f64], shape: &[usize]) -> Vec<f64> {
    let n = data.len();
    let mut out = vec![0.0; n];
    let nd = shape.len();
    let mut idx = vec![0usize; nd];
    for (f_pos, &v) in data.iter().enumerate() {
        // Fortran order: first index varies fastest.
        let mut r = f_pos;
        for d in 0..nd {
            idx[d] = r % shape[d];
            r /= shape[d];
        }
        let mut c_pos = 0;
        for d in 0..nd {
            c_pos = c_pos * shape[d] + idx[d];
        }
        out[c_pos] = v;
    }
    out
}

/// A dense matrix from a scipy CSC/CSR matrix object (its state dict), or a dense 2-D ndarray.
pub fn dense_matrix(v: &Py) -> Result<NdArray, String> {
    match v {
        Py::Array(a) if a.shape.len() == 2 => Ok((**a).clone()),
        Py::Array(a) => Err(format!("expected a 2-D array, found shape {:?}", a.shape)),
        Py::Object {
            class,
            state: Some(st),
        } if class.contains("csc_matrix")
            || class.contains("csr_matrix")
            || class.contains("csc_array")
            || class.contains("csr_array") =>
        {
            let get = |k: &str| -> Result<&NdArray, String> {
                match st.get(k) {
                    Some(Py::Array(a)) => Ok(a),
                    Some(other) => Err(format!("sparse matrix field '{k}' is a {}", other.kind())),
                    None => Err(format!("sparse matrix has no field '{k}'")),
                }
            };
            let shape = match st.get("_shape").or_else(|| st.get("shape")) {
                Some(Py::List(d)) if d.len() == 2 => match (&d[0], &d[1]) {
                    (Py::Int(r), Py::Int(c)) if *r >= 0 && *c >= 0 => (*r as usize, *c as usize),
                    _ => return Err("sparse matrix shape is not two ints".into()),
                },
                _ => return Err("sparse matrix has no '_shape'".into()),
            };
            let (data, indices, indptr) = (get("data")?, get("indices")?, get("indptr")?);
            let csc = class.contains("csc");
            let (outer, inner) = if csc {
                (shape.1, shape.0)
            } else {
                (shape.0, shape.1)
            };
            if indptr.data.len() != outer + 1 || indices.data.len() != data.data.len() {
                return Err(format!(
                    "sparse matrix index arrays are inconsistent with shape {shape:?}"
                ));
            }
            // A MANO J_regressor is 16 x 778; refuse a forged shape before allocating it.
            let cells = shape
                .0
                .checked_mul(shape.1)
                .filter(|&c| c * 8 <= MAX_DECODED_BYTES)
                .ok_or_else(|| format!("sparse matrix shape {shape:?} is too large"))?;
            let mut dense = vec![0.0; cells];
            for o in 0..outer {
                let (a, b) = (indptr.data[o] as usize, indptr.data[o + 1] as usize);
                if a > b || b > data.data.len() {
                    return Err("sparse matrix indptr is not monotone or out of range".into());
                }
                for k in a..b {
                    let i = indices.data[k] as usize;
                    if i >= inner {
                        return Err(format!("sparse matrix index {i} out of range {inner}"));
                    }
                    let (r, c) = if csc { (i, o) } else { (o, i) };
                    dense[r * shape.1 + c] += data.data[k];
                }
            }
            Ok(NdArray {
                shape: vec![shape.0, shape.1],
                data: dense,
            })
        }
        other => Err(format!("expected a matrix, found a {}", other.kind())),
    }
}

/// An ndarray from a numpy array or a chumpy `Ch` object (whose state holds the array as `x`).
pub fn array(v: &Py) -> Result<NdArray, String> {
    match v {
        Py::Array(a) => Ok((**a).clone()),
        Py::Object { class, state } if class.starts_with("chumpy") => {
            match state.as_deref().and_then(|s| s.get("x")) {
                Some(Py::Array(a)) => Ok((**a).clone()),
                _ => Err(format!(
                    "is a chumpy object ({class}) without a plain array inside; convert the file once with \
                 chumpy installed: python -c \"import pickle, numpy as np; d = pickle.load(open('MANO_RIGHT.pkl', 'rb'), \
                 encoding='latin1'); np.savez('MANO_RIGHT.npz', **{{k: np.array(v.todense() if hasattr(v, 'todense') else v) \
                 for k, v in d.items() if not isinstance(v, str)}})\" and pass the .npz"
                )),
            }
        }
        Py::Int(i) => Ok(NdArray {
            shape: vec![],
            data: vec![*i as f64],
        }),
        Py::Float(f) => Ok(NdArray {
            shape: vec![],
            data: vec![*f],
        }),
        other => Err(format!("is a {}, expected an array", other.kind())),
    }
}
