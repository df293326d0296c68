//! The pickle machine: runs a parsed opcode stream into an arena of nodes, as Python's unpickler
//! does, so a memo reference (`GET`) points at the one shared node instead of copying it.
//!
//! repugnant-pickle's own evaluator copies a memo entry at every reference and then expands all of
//! them, so a few hundred bytes of nested references ("billion laughs") grow exponentially; here
//! every opcode adds at most one node and every reference is an index, so the arena is linear in
//! the file's size. [`super::pickle`] converts the arena into values, sharing converted nodes too.

use repugnant_pickle::ops::PickleOp;
use std::collections::HashMap;

/// An index into [`Machine::nodes`].
pub type Id = usize;

/// One object built by the pickle stream.
#[derive(Debug)]
pub enum Node<'a> {
    /// None, a bool, number, string or bytes: the opcode that pushed it.
    Scalar(&'a PickleOp<'a>),
    /// A list, tuple, set or frozenset.
    Seq(Vec<Id>),
    /// A dict, entries in file order.
    Dict(Vec<(Id, Id)>),
    /// A class or function named `module.name`.
    Global(String),
    /// `func(*args)` (`REDUCE`), `cls.__new__(cls, *args)` (`NEWOBJ`, `new` set) or an old-style
    /// instance (`INST` / `OBJ`), with the state `BUILD` gave it and any `SETITEM`s.
    Call {
        /// The callable or class (a node, usually a [`Node::Global`]).
        func: Id,
        /// The argument tuple.
        args: Vec<Id>,
        /// Created by `NEWOBJ`/`INST`/`OBJ` rather than called.
        new: bool,
        /// The `BUILD` state.
        state: Option<Id>,
        /// Entries set on it (an `OrderedDict`).
        items: Vec<(Id, Id)>,
    },
}

/// The arena and the root node of a pickle stream.
pub struct Machine<'a> {
    /// Every node built, in creation order.
    pub nodes: Vec<Node<'a>>,
    /// The value `STOP` returned.
    pub root: Id,
}

/// Opcode-level slot on the stack: a node or a `MARK`.
#[derive(Clone, Copy)]
enum Slot {
    Mark,
    Node(Id),
}

/// Runs `ops` (without `FRAME`s) to `STOP`.
pub fn run<'a>(ops: &'a [PickleOp<'a>]) -> Result<Machine<'a>, String> {
    let mut m = Machine {
        nodes: Vec::new(),
        root: 0,
    };
    let mut stack: Vec<Slot> = Vec::new();
    let mut memo: HashMap<u32, Id> = HashMap::new();
    let pop = |stack: &mut Vec<Slot>| -> Result<Id, String> {
        match stack.pop() {
            Some(Slot::Node(id)) => Ok(id),
            Some(Slot::Mark) => Err("a MARK where a value was expected".into()),
            None => Err("stack underflow".into()),
        }
    };
    let pop_mark = |stack: &mut Vec<Slot>| -> Result<Vec<Id>, String> {
        let at = stack
            .iter()
            .rposition(|s| matches!(s, Slot::Mark))
            .ok_or("no MARK on the stack")?;
        let items = stack[at + 1..]
            .iter()
            .map(|s| match s {
                Slot::Node(id) => *id,
                Slot::Mark => unreachable!("the last mark is at `at`"),
            })
            .collect();
        stack.truncate(at);
        Ok(items)
    };
    let top = |stack: &Vec<Slot>| -> Result<Id, String> {
        match stack.last() {
            Some(Slot::Node(id)) => Ok(*id),
            _ => Err("no value on the stack".into()),
        }
    };
    fn pairs(items: Vec<Id>) -> Result<Vec<(Id, Id)>, String> {
        if !items.len().is_multiple_of(2) {
            return Err("odd number of items for a dict".into());
        }
        Ok(items.chunks_exact(2).map(|c| (c[0], c[1])).collect())
    }
    fn push<'a>(m: &mut Machine<'a>, stack: &mut Vec<Slot>, n: Node<'a>) {
        m.nodes.push(n);
        stack.push(Slot::Node(m.nodes.len() - 1));
    }
    for op in ops {
        use PickleOp as P;
        match op {
            P::PROTO(p) if *p > 5 => return Err(format!("pickle protocol {p} is not supported")),
            P::PROTO(_) | P::FRAME(_) => {}
            P::STOP => {
                m.root = pop(&mut stack)?;
                return Ok(m);
            }
            P::MARK => stack.push(Slot::Mark),
            P::POP => {
                stack.pop().ok_or("stack underflow")?;
            }
            P::POP_MARK => {
                pop_mark(&mut stack)?;
            }
            P::DUP => {
                let t = top(&stack)?;
                stack.push(Slot::Node(t));
            }
            P::NONE
            | P::NEWTRUE
            | P::NEWFALSE
            | P::INT(_)
            | P::BININT(_)
            | P::BININT1(_)
            | P::BININT2(_)
            | P::LONG(_)
            | P::LONG1(_)
            | P::LONG4(_)
            | P::FLOAT(_)
            | P::BINFLOAT(_)
            | P::STRING(_)
            | P::BINSTRING(_)
            | P::SHORT_BINSTRING(_)
            | P::UNICODE(_)
            | P::BINUNICODE(_)
            | P::SHORT_BINUNICODE(_)
            | P::BINUNICODE8(_)
            | P::BINBYTES(_)
            | P::SHORT_BINBYTES(_)
            | P::BINBYTES8(_)
            | P::BYTEARRAY8(_) => push(&mut m, &mut stack, Node::Scalar(op)),
            P::EMPTY_LIST | P::EMPTY_TUPLE | P::EMPTY_SET => {
                push(&mut m, &mut stack, Node::Seq(Vec::new()))
            }
            P::EMPTY_DICT => push(&mut m, &mut stack, Node::Dict(Vec::new())),
            P::LIST | P::TUPLE | P::FROZENSET => {
                let items = pop_mark(&mut stack)?;
                push(&mut m, &mut stack, Node::Seq(items));
            }
            P::TUPLE1 | P::TUPLE2 | P::TUPLE3 => {
                let n = match op {
                    P::TUPLE1 => 1,
                    P::TUPLE2 => 2,
                    _ => 3,
                };
                let mut items = (0..n)
                    .map(|_| pop(&mut stack))
                    .collect::<Result<Vec<_>, _>>()?;
                items.reverse();
                push(&mut m, &mut stack, Node::Seq(items));
            }
            P::DICT => {
                let items = pairs(pop_mark(&mut stack)?)?;
                push(&mut m, &mut stack, Node::Dict(items));
            }
            P::APPEND | P::APPENDS | P::ADDITEMS => {
                let items = if matches!(op, P::APPEND) {
                    vec![pop(&mut stack)?]
                } else {
                    pop_mark(&mut stack)?
                };
                match &mut m.nodes[top(&stack)?] {
                    Node::Seq(v) => v.extend(items),
                    _ => return Err("APPEND to a value that is not a list".into()),
                }
            }
            P::SETITEM | P::SETITEMS => {
                let items = if matches!(op, P::SETITEM) {
                    let v = pop(&mut stack)?;
                    let k = pop(&mut stack)?;
                    vec![(k, v)]
                } else {
                    pairs(pop_mark(&mut stack)?)?
                };
                match &mut m.nodes[top(&stack)?] {
                    Node::Dict(d) => d.extend(items),
                    Node::Call { items: d, .. } => d.extend(items),
                    _ => return Err("SETITEM on a value that is not a dict".into()),
                }
            }
            P::GLOBAL(module, name) => {
                push(&mut m, &mut stack, Node::Global(format!("{module}.{name}")))
            }
            P::STACK_GLOBAL => {
                let name = pop(&mut stack)?;
                let module = pop(&mut stack)?;
                let text = |id: Id| match &m.nodes[id] {
                    Node::Scalar(P::BINUNICODE(s) | P::SHORT_BINUNICODE(s) | P::BINUNICODE8(s)) => {
                        Ok(s.to_string())
                    }
                    _ => Err("STACK_GLOBAL without string names".to_string()),
                };
                let g = format!("{}.{}", text(module)?, text(name)?);
                push(&mut m, &mut stack, Node::Global(g));
            }
            P::REDUCE | P::NEWOBJ => {
                let args = pop(&mut stack)?;
                let func = pop(&mut stack)?;
                let args = match &m.nodes[args] {
                    Node::Seq(v) => v.clone(),
                    _ => return Err("REDUCE arguments are not a tuple".into()),
                };
                let new = matches!(op, P::NEWOBJ);
                push(&mut m, &mut stack, call(func, args, new));
            }
            P::NEWOBJ_EX => {
                let _kwargs = pop(&mut stack)?;
                let args = pop(&mut stack)?;
                let func = pop(&mut stack)?;
                let args = match &m.nodes[args] {
                    Node::Seq(v) => v.clone(),
                    _ => return Err("NEWOBJ_EX arguments are not a tuple".into()),
                };
                push(&mut m, &mut stack, call(func, args, true));
            }
            P::INST(module, name) => {
                let args = pop_mark(&mut stack)?;
                m.nodes.push(Node::Global(format!("{module}.{name}")));
                let func = m.nodes.len() - 1;
                push(&mut m, &mut stack, call(func, args, true));
            }
            P::OBJ => {
                let mut args = pop_mark(&mut stack)?;
                if args.is_empty() {
                    return Err("OBJ without a class".into());
                }
                let func = args.remove(0);
                push(&mut m, &mut stack, call(func, args, true));
            }
            P::BUILD => {
                let st = pop(&mut stack)?;
                let target = top(&stack)?;
                let more = match &m.nodes[st] {
                    Node::Dict(d) => Some(d.clone()),
                    _ => None,
                };
                match &mut m.nodes[target] {
                    Node::Call { state, .. } => *state = Some(st),
                    Node::Dict(d) => d.extend(more.ok_or("BUILD of a dict with a non-dict state")?),
                    _ => return Err("BUILD on a value that is not an object".into()),
                }
            }
            P::PUT(_) | P::BINPUT(_) | P::LONG_BINPUT(_) | P::MEMOIZE => {
                let key = match op {
                    P::PUT(s) => s
                        .trim()
                        .parse()
                        .map_err(|_| format!("bad memo key '{s}'"))?,
                    P::BINPUT(k) => *k as u32,
                    P::LONG_BINPUT(k) => *k,
                    _ => memo.len() as u32,
                };
                memo.insert(key, top(&stack)?);
            }
            P::GET(_) | P::BINGET(_) | P::LONG_BINGET(_) => {
                let key: u32 = match op {
                    P::GET(s) => s
                        .trim()
                        .parse()
                        .map_err(|_| format!("bad memo key '{s}'"))?,
                    P::BINGET(k) => *k as u32,
                    P::LONG_BINGET(k) => *k,
                    _ => unreachable!("matched above"),
                };
                let id = *memo
                    .get(&key)
                    .ok_or_else(|| format!("memo reference {key} before its definition"))?;
                stack.push(Slot::Node(id));
            }
            P::PERSID(_) | P::BINPERSID => {
                return Err("persistent ids (torch.save files) are not MANO pickles".into());
            }
            other => return Err(format!("unsupported pickle opcode {other:?}")),
        }
    }
    Err("the pickle stream ends before its STOP opcode (truncated or corrupted file)".into())
}

fn call<'a>(func: Id, args: Vec<Id>, new: bool) -> Node<'a> {
    Node::Call {
        func,
        args,
        new,
        state: None,
        items: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::super::pickle::{MAX_DECODED_BYTES, Py, decode};
    use crate::motion::Side;
    use std::rc::Rc;

    /// The "billion laughs" pickle: 30 nested lists, each of 10 memo references to the one
    /// below (10^30 leaves when references are copied; Python shares them).
    fn laughs(levels: u8) -> Vec<u8> {
        let mut b = b"\x80\x02]q\x00".to_vec();
        for level in 1..=levels {
            b.push(b'(');
            for _ in 0..10 {
                b.extend([b'h', level - 1]);
            }
            b.extend([b'l', b'q', level]);
        }
        b.push(b'.');
        b
    }

    #[test]
    fn memo_references_are_shared_not_copied() {
        let v = decode(&laughs(30)).unwrap();
        let mut depth = 0;
        let mut cur = &v;
        while let Py::List(items) = cur {
            if items.is_empty() {
                break;
            }
            assert_eq!(items.len(), 10);
            // All ten entries are the one decoded list below, not copies of it.
            for it in items.iter() {
                match (it, &items[0]) {
                    (Py::List(a), Py::List(b)) => assert!(Rc::ptr_eq(a, b)),
                    other => panic!("expected lists, got {other:?}"),
                }
            }
            cur = &items[0];
            depth += 1;
        }
        assert_eq!(depth, 30);
    }

    #[test]
    fn a_bomb_as_a_mano_file_fails_naming_the_file() {
        let dir = std::env::temp_dir().join(format!("sight-pickle-bomb-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("laughs.pkl");
        std::fs::write(&p, laughs(30)).unwrap();
        let e = format!(
            "{:#}",
            crate::hand::mano::load(&p, Side::Right, true).unwrap_err()
        );
        assert!(
            e.contains("laughs.pkl") && e.contains("expected a dict"),
            "{e}"
        );
        // Self-containing lists are refused, not looped over.
        let p = dir.join("cycle.pkl");
        std::fs::write(&p, b"\x80\x02]q\x00h\x00a.").unwrap();
        let e = format!(
            "{:#}",
            crate::hand::mano::load(&p, Side::Right, true).unwrap_err()
        );
        assert!(e.contains("cycle.pkl") && e.contains("recursive"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// One memoised 1 MiB array state built into `copies` arrays: each copy is a new array in
    /// Python too, so the decoded size grows with the copies and the cap must stop it.
    fn array_copies(copies: usize) -> Vec<u8> {
        let n = 131072usize;
        let mut b = b"\x80\x02(".to_vec();
        b.extend(b"cnumpy.core.multiarray\n_reconstruct\nq\x01");
        b.extend(b"cnumpy\nndarray\nK\x00\x85U\x01b\x87q\x02R");
        b.extend(b"(K\x01(J");
        b.extend((n as i32).to_le_bytes());
        b.extend(b"tcnumpy\ndtype\nU\x02f8K\x00K\x01\x87R(K\x03U\x01<NNNJ");
        b.extend((-1i32).to_le_bytes());
        b.push(b'J');
        b.extend((-1i32).to_le_bytes());
        b.extend(b"K\x00tb\x89T");
        b.extend(((n * 8) as u32).to_le_bytes());
        b.extend(vec![0u8; n * 8]);
        b.extend(b"tq\x03b");
        for _ in 1..copies {
            b.extend(b"h\x01h\x02Rh\x03b");
        }
        b.extend(b"l.");
        b
    }

    #[test]
    fn decoded_size_is_capped() {
        let few = decode(&array_copies(4)).unwrap();
        match &few {
            Py::List(a) => {
                assert_eq!(a.len(), 4);
                assert!(matches!(&a[3], Py::Array(x) if x.data.len() == 131072));
            }
            other => panic!("{other:?}"),
        }
        let copies = MAX_DECODED_BYTES / (1 << 20) + 8;
        let e = decode(&array_copies(copies)).unwrap_err();
        assert!(e.contains("decodes to more than 256 MiB"), "{e}");
    }
}
