//! Reading Python pickles of numpy arrays and scipy sparse matrices, without running Python.
//!
//! `repugnant-pickle` decodes the opcode stream (protocols 0-5) into a structural value tree; this
//! module interprets the few constructors a MANO file uses: `numpy.core.multiarray._reconstruct`
//! (+ `numpy.dtype`), `numpy._core.numeric._frombuffer` (protocol 5), `_codecs.encode` (Python 3
//! writing Python 2 byte strings), `copy_reg._reconstructor` / `NEWOBJ` objects with a state dict
//! (scipy's `csc_matrix`, chumpy's `Ch`), and plain dicts, lists, tuples and scalars.

use repugnant_pickle::{SequenceType, Value, ops::PickleOp};

/// A numeric n-dimensional array, row-major, converted to f64.
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    /// Dimensions.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f64>,
}

/// A decoded Python value.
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
    Str(String),
    /// A byte string (or a Python 2 `str` that is not UTF-8).
    Bytes(Vec<u8>),
    /// A list or tuple.
    List(Vec<Py>),
    /// A dict with its entries in file order.
    Dict(Vec<(Py, Py)>),
    /// A numpy array.
    Array(NdArray),
    /// Any other object: its class and the state it was built with.
    Object {
        /// `module.Class`.
        class: String,
        /// The `BUILD` state (often a dict of attributes).
        state: Option<Box<Py>>,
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
            Py::Str(s) => Some(s),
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
}

/// Decodes a pickle byte stream into a [`Py`] value.
pub fn decode(bytes: &[u8]) -> Result<Py, String> {
    let (_, ops) = repugnant_pickle::parse_ops::<nom::error::Error<&[u8]>>(bytes)
        .map_err(|e| format!("not a pickle stream ({})", short(&format!("{e:?}"))))?;
    if !ops.iter().any(|o| matches!(o, PickleOp::STOP)) {
        return Err(
            "the pickle stream ends before its STOP opcode (truncated or corrupted file)".into(),
        );
    }
    // FRAME (protocol 4+) only groups opcodes for buffered reading; repugnant-pickle would push it
    // onto the stack, so drop it.
    let ops: Vec<PickleOp> = ops
        .into_iter()
        .filter(|o| !matches!(o, PickleOp::FRAME(_)))
        .collect();
    let (stack, _memo) =
        repugnant_pickle::evaluate(&ops, true).map_err(|e| format!("malformed pickle: {e}"))?;
    let top = stack.into_iter().last().ok_or("empty pickle stream")?;
    convert(&top, 0)
}

fn short(s: &str) -> String {
    s.chars().take(120).collect()
}

const MAX_DEPTH: usize = 64;

fn global_name(v: &Value) -> Option<String> {
    match v {
        Value::Raw(op) => match op.as_ref() {
            PickleOp::GLOBAL(m, n) => Some(format!("{m}.{n}")),
            _ => None,
        },
        // repugnant-pickle keeps STACK_GLOBAL as a tuple of (name, module).
        Value::Global(t, args) if args.is_empty() => match t.as_ref() {
            Value::Seq(SequenceType::Tuple, parts) if parts.len() == 2 => {
                match (&parts[1], &parts[0]) {
                    (Value::String(m), Value::String(n)) => Some(format!("{m}.{n}")),
                    _ => None,
                }
            }
            _ => global_name(t),
        },
        _ => None,
    }
}

fn seq_items<'v, 'a>(v: &'v Value<'a>) -> Option<&'v [Value<'a>]> {
    match v {
        Value::Seq(_, items) => Some(items),
        _ => None,
    }
}

/// Dict entries: repugnant-pickle stores SETITEM pairs as 2-tuples and SETITEMS batches as a tuple
/// of 2-tuples; flatten both (keys here are strings, so a pair is recognised by a string first).
fn dict_entries<'v, 'a>(items: &'v [Value<'a>], out: &mut Vec<(&'v Value<'a>, &'v Value<'a>)>) {
    for it in items {
        if let Value::Seq(SequenceType::Tuple, kv) = it {
            if kv.len() == 2 && !matches!(kv[0], Value::Seq(..)) {
                out.push((&kv[0], &kv[1]));
            } else {
                dict_entries(kv, out);
            }
        }
    }
}

fn convert(v: &Value, depth: usize) -> Result<Py, String> {
    if depth > MAX_DEPTH {
        return Err("pickle nesting is too deep".into());
    }
    let rec = |x: &Value| convert(x, depth + 1);
    Ok(match v {
        Value::None => Py::None,
        Value::Bool(b) => Py::Bool(*b),
        Value::Int(i) => Py::Int(*i),
        Value::Float(f) => Py::Float(*f),
        Value::String(s) => Py::Str(s.to_string()),
        Value::Bytes(b) => Py::Bytes(b.to_vec()),
        Value::BigInt(b) => return Err(format!("integer {b} does not fit in 64 bits")),
        Value::Seq(SequenceType::Dict, items) => {
            let mut entries = Vec::new();
            dict_entries(items, &mut entries);
            let entry = |(k, v): (&Value, &Value)| -> Result<(Py, Py), String> {
                let key = rec(k)?;
                let value = rec(v).map_err(|e| match key.as_str() {
                    Some(name) => format!("field '{name}': {e}"),
                    None => e,
                })?;
                Ok((key, value))
            };
            Py::Dict(
                entries
                    .into_iter()
                    .map(entry)
                    .collect::<Result<_, String>>()?,
            )
        }
        Value::Seq(_, items) => Py::List(items.iter().map(rec).collect::<Result<_, _>>()?),
        Value::Build(target, state) => build(target, state, depth)?,
        Value::Global(callable, args) => {
            let name = global_name(callable).unwrap_or_else(|| "<unknown callable>".into());
            let args = args.first().and_then(seq_items).unwrap_or(&[]);
            reduce(&name, args, depth)?
        }
        Value::Object(cls, _) => Py::Object {
            class: global_name(cls).unwrap_or_else(|| "<unknown class>".into()),
            state: None,
        },
        Value::Raw(op) => match op.as_ref() {
            PickleOp::GLOBAL(m, n) => Py::Object {
                class: format!("{m}.{n}"),
                state: None,
            },
            PickleOp::FLOAT(s) => Py::Float(
                s.trim()
                    .parse()
                    .map_err(|_| format!("bad float literal '{s}'"))?,
            ),
            PickleOp::INT(s) | PickleOp::LONG(s) => Py::Int(
                s.trim()
                    .trim_end_matches('L')
                    .parse()
                    .map_err(|_| format!("bad int literal '{s}'"))?,
            ),
            PickleOp::STRING(s) | PickleOp::UNICODE(s) => {
                Py::Str(s.trim_matches(|c| c == '\'' || c == '"').to_string())
            }
            other => return Err(format!("unsupported pickle opcode {other:?}")),
        },
        Value::RawNum(op) => match op {
            PickleOp::FLOAT(s) => Py::Float(
                s.trim()
                    .parse()
                    .map_err(|_| format!("bad float literal '{s}'"))?,
            ),
            PickleOp::INT(s) | PickleOp::LONG(s) => Py::Int(
                s.trim()
                    .trim_end_matches('L')
                    .parse()
                    .map_err(|_| format!("bad int literal '{s}'"))?,
            ),
            other => return Err(format!("unsupported number {other:?}")),
        },
        Value::Ref(id) => {
            return Err(format!(
                "unresolved memo reference {id} (recursive structure)"
            ));
        }
        Value::PersId(_) => {
            return Err("persistent ids (torch.save files) are not MANO pickles".into());
        }
        Value::App(..) => return Err("unsupported pickle construct".into()),
    })
}

/// `callable(*args)` for the callables a MANO pickle uses.
fn reduce(name: &str, args: &[Value], depth: usize) -> Result<Py, String> {
    let rec = |x: &Value| convert(x, depth + 1);
    match name {
        "numpy.core.multiarray._reconstruct" | "numpy._core.multiarray._reconstruct" => {
            Ok(Py::Object {
                class: "numpy.ndarray".into(),
                state: None,
            })
        }
        "numpy.dtype" => {
            let descr = args
                .first()
                .map(rec)
                .transpose()?
                .and_then(|d| d.as_str().map(str::to_string));
            Ok(Py::Object {
                class: "numpy.dtype".into(),
                state: Some(Box::new(Py::Str(
                    descr.ok_or("numpy.dtype without a type code")?,
                ))),
            })
        }
        "_codecs.encode" => {
            // Python 3 writes a Python 2 byte string as encode(text, 'latin1'): one char per byte.
            let text = args.first().map(rec).transpose()?;
            match text {
                Some(Py::Str(s)) => s
                    .chars()
                    .map(|c| {
                        u8::try_from(c as u32).map_err(|_| {
                            "non-latin1 character in an encoded byte string".to_string()
                        })
                    })
                    .collect::<Result<Vec<u8>, _>>()
                    .map(Py::Bytes),
                _ => Err("_codecs.encode without a string".into()),
            }
        }
        "numpy.core.numeric._frombuffer" | "numpy._core.numeric._frombuffer" => {
            let a: Vec<Py> = args.iter().map(rec).collect::<Result<_, _>>()?;
            let (buf, dtype, shape, order) = match a.as_slice() {
                [b, d, s, o] => (b, d, s, o),
                _ => return Err("numpy _frombuffer with unexpected arguments".into()),
            };
            let fortran = order.as_str() == Some("F");
            array_from_parts(dtype, shape, fortran, buf)
        }
        "copy_reg._reconstructor" | "copyreg._reconstructor" => {
            let class = args
                .first()
                .and_then(global_name)
                .unwrap_or_else(|| "<unknown class>".into());
            Ok(Py::Object { class, state: None })
        }
        "collections.OrderedDict" => Ok(Py::Dict(vec![])),
        "__builtin__.set" | "builtins.set" | "__builtin__.frozenset" | "builtins.frozenset" => {
            Ok(Py::List(args.iter().map(rec).collect::<Result<_, _>>()?))
        }
        other => Ok(Py::Object {
            class: other.to_string(),
            state: None,
        }),
    }
}

/// `BUILD`: sets an object's state; for ndarrays and dtypes the state holds the data.
fn build(target: &Value, state: &Value, depth: usize) -> Result<Py, String> {
    let t = convert(target, depth + 1)?;
    let s = convert(state, depth + 1)?;
    match t {
        Py::Object { class, .. } if class == "numpy.ndarray" => ndarray_from_state(&s),
        Py::Object {
            class,
            state: Some(descr),
        } if class == "numpy.dtype" => {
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
                state: Some(Box::new(Py::List(vec![*descr, Py::Str(order)]))),
            })
        }
        Py::Object { class, .. } => Ok(Py::Object {
            class,
            state: Some(Box::new(s)),
        }),
        Py::Dict(mut d) => {
            if let Py::Dict(more) = s {
                d.extend(more);
            }
            Ok(Py::Dict(d))
        }
        other => Ok(other),
    }
}

fn ndarray_from_state(s: &Py) -> Result<Py, String> {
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
    array_from_parts(&items[2], &items[1], fortran, &items[4])
}

fn array_from_parts(dtype: &Py, shape: &Py, fortran: bool, raw: &Py) -> Result<Py, String> {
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
        } if class == "numpy.dtype" => match st.as_ref() {
            Py::List(v) => (
                v[0].as_str().unwrap_or("").to_string(),
                v.get(1).and_then(|o| o.as_str()).unwrap_or("|").to_string(),
            ),
            Py::Str(c) => (c.clone(), "|".to_string()),
            _ => return Err("bad numpy dtype".into()),
        },
        Py::Str(c) => (c.clone(), "|".to_string()),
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
    let n: usize = shape.iter().product();
    let width = match code.as_str() {
        "f8" | "i8" | "u8" => 8,
        "f4" | "i4" | "u4" => 4,
        "f2" | "i2" | "u2" => 2,
        "i1" | "u1" | "b1" => 1,
        other => return Err(format!("unsupported numpy dtype '{other}'")),
    };
    if bytes.len() != n * width {
        return Err(format!(
            "array of shape {shape:?} and dtype {code} needs {} bytes, found {}",
            n * width,
            bytes.len()
        ));
    }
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
    Ok(Py::Array(NdArray { shape, data }))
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
        Py::Array(a) if a.shape.len() == 2 => Ok(a.clone()),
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
            let mut dense = vec![0.0; shape.0 * shape.1];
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
        Py::Array(a) => Ok(a.clone()),
        Py::Object { class, state } if class.starts_with("chumpy") => {
            match state.as_deref().and_then(|s| s.get("x")) {
                Some(Py::Array(a)) => Ok(a.clone()),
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
