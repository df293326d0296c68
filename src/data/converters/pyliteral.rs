//! A safe reader for the HOI4D object-pose files the official loader reads with Python's `eval`:
//! JSON, or a Python literal (single-quoted strings, `True`/`False`/`None`, tuples, trailing
//! commas). Nothing is executed: a name, a call or an operator is an error naming its position.

use serde_json::{Map, Number, Value};

/// Parses `text` as JSON, else as a Python literal; errors give the line and column.
pub fn parse(text: &str) -> Result<Value, String> {
    if let Ok(v) = serde_json::from_str::<Value>(text) {
        return Ok(v);
    }
    let mut p = P {
        s: text.as_bytes(),
        i: 0,
        depth: 0,
    };
    let v = p.value()?;
    p.ws();
    if p.i < p.s.len() {
        return Err(p.err("unexpected text after the value"));
    }
    Ok(v)
}

struct P<'a> {
    s: &'a [u8],
    i: usize,
    depth: usize,
}

const MAX_DEPTH: usize = 64;

impl P<'_> {
    fn err(&self, what: &str) -> String {
        let before = &self.s[..self.i.min(self.s.len())];
        let line = before.iter().filter(|&&c| c == b'\n').count() + 1;
        let col = before.iter().rev().take_while(|&&c| c != b'\n').count() + 1;
        format!(
            "neither JSON nor a plain Python literal at line {line}, column {col}: {what} (the official loader evals this file; sight reads only literals and never runs it)"
        )
    }

    fn ws(&mut self) {
        while self.i < self.s.len() {
            match self.s[self.i] {
                b' ' | b'\t' | b'\n' | b'\r' => self.i += 1,
                b'#' => {
                    while self.i < self.s.len() && self.s[self.i] != b'\n' {
                        self.i += 1;
                    }
                }
                _ => break,
            }
        }
    }

    fn peek(&mut self) -> Option<u8> {
        self.ws();
        self.s.get(self.i).copied()
    }

    fn value(&mut self) -> Result<Value, String> {
        self.depth += 1;
        if self.depth > MAX_DEPTH {
            return Err(self.err("nesting is too deep"));
        }
        let v = match self.peek() {
            None => Err(self.err("the text ends where a value should be")),
            Some(b'{') => self.dict(),
            Some(b'[') => self.seq(b']'),
            Some(b'(') => self.seq(b')'),
            Some(b'"') | Some(b'\'') => self.string().map(Value::String),
            Some(c) if c == b'-' || c == b'+' || c == b'.' || c.is_ascii_digit() => self.number(),
            Some(c) if c.is_ascii_alphabetic() || c == b'_' => {
                let start = self.i;
                while self
                    .s
                    .get(self.i)
                    .is_some_and(|c| c.is_ascii_alphanumeric() || *c == b'_')
                {
                    self.i += 1;
                }
                match &self.s[start..self.i] {
                    b"True" | b"true" => Ok(Value::Bool(true)),
                    b"False" | b"false" => Ok(Value::Bool(false)),
                    b"None" | b"null" => Ok(Value::Null),
                    name => {
                        self.i = start;
                        Err(self.err(&format!(
                            "the name '{}' is code, not a literal",
                            String::from_utf8_lossy(name)
                        )))
                    }
                }
            }
            Some(c) => Err(self.err(&format!("unexpected character '{}'", c as char))),
        };
        self.depth -= 1;
        v
    }

    fn dict(&mut self) -> Result<Value, String> {
        self.i += 1;
        let mut m = Map::new();
        loop {
            if self.peek() == Some(b'}') {
                self.i += 1;
                return Ok(Value::Object(m));
            }
            let key = match self.value()? {
                Value::String(s) => s,
                Value::Number(n) => n.to_string(),
                _ => return Err(self.err("a dict key must be a string or a number")),
            };
            if self.peek() != Some(b':') {
                return Err(self.err("expected ':' after a dict key"));
            }
            self.i += 1;
            let v = self.value()?;
            m.insert(key, v);
            match self.peek() {
                Some(b',') => self.i += 1,
                Some(b'}') => {}
                _ => return Err(self.err("expected ',' or '}' in a dict")),
            }
        }
    }

    fn seq(&mut self, close: u8) -> Result<Value, String> {
        self.i += 1;
        let mut v = Vec::new();
        loop {
            if self.peek() == Some(close) {
                self.i += 1;
                return Ok(Value::Array(v));
            }
            v.push(self.value()?);
            match self.peek() {
                Some(b',') => self.i += 1,
                Some(c) if c == close => {}
                _ => {
                    return Err(self.err(&format!("expected ',' or '{}'", close as char)));
                }
            }
        }
    }

    fn string(&mut self) -> Result<String, String> {
        let q = self.s[self.i];
        self.i += 1;
        let mut out = Vec::new();
        while let Some(&c) = self.s.get(self.i) {
            self.i += 1;
            if c == q {
                return String::from_utf8(out).map_err(|_| self.err("a string is not UTF-8"));
            }
            if c == b'\\' {
                let Some(&e) = self.s.get(self.i) else { break };
                self.i += 1;
                out.push(match e {
                    b'n' => b'\n',
                    b't' => b'\t',
                    b'r' => b'\r',
                    other => other,
                });
            } else {
                out.push(c);
            }
        }
        Err(self.err("a string is not closed"))
    }

    fn number(&mut self) -> Result<Value, String> {
        let start = self.i;
        while self
            .s
            .get(self.i)
            .is_some_and(|c| c.is_ascii_digit() || b"+-.eE".contains(c))
        {
            self.i += 1;
        }
        let t = std::str::from_utf8(&self.s[start..self.i]).unwrap_or("");
        let x: f64 = t.parse().map_err(|_| {
            self.i = start;
            self.err(&format!("'{t}' is not a number"))
        })?;
        Number::from_f64(x)
            .map(Value::Number)
            .ok_or_else(|| self.err("a number is not finite"))
    }
}

#[cfg(test)]
mod tests {
    use super::parse;

    #[test]
    fn reads_python_literals_and_refuses_code() {
        let v = parse("{'dataList': [{'label': 'kettle', 'ok': True, 'c': (1, -2.5e-1,)},], }")
            .unwrap();
        assert_eq!(v["dataList"][0]["label"], "kettle");
        assert_eq!(v["dataList"][0]["c"][1], -0.25);
        let e = parse("{'a': __import__('os').system('true')}").unwrap_err();
        assert!(
            e.contains("'__import__' is code") && e.contains("line 1"),
            "{e}"
        );
        assert!(
            parse("{'a': 1} + 2")
                .unwrap_err()
                .contains("after the value")
        );
    }
}
