//! Log hygiene for text that peers control (tasks, frame ids, encodings, topic data): escaped
//! so it cannot forge log lines or send terminal control sequences, and cut to a length so a
//! 1 MB task does not become a 1 MB log line. Two layers: [`printable`] where such text is
//! formatted into a message, and [`SafeStderr`], the log writer, which escapes any control
//! character that still reaches a log line (an error text quoting a message, say).

use std::io::Write;
use std::time::{Duration, Instant};

/// `s` with control characters, quotes and backslashes escaped (Rust's `escape_debug`) and cut
/// to `max` characters, with the number of characters left out when it is cut.
pub fn printable(s: &str, max: usize) -> String {
    let n = s.chars().count();
    let mut out: String = s.chars().take(max).flat_map(char::escape_debug).collect();
    if n > max {
        out.push_str(&format!("... ({} more characters)", n - max));
    }
    out
}

/// Whether `b[i..]` starts an SGR colour sequence (`ESC [ digits;... m`), which the log
/// formatter itself writes on a terminal.
fn sgr_at(b: &[u8], i: usize) -> Option<usize> {
    if b.get(i + 1) != Some(&b'[') {
        return None;
    }
    let mut j = i + 2;
    while j < b.len() && (b[j].is_ascii_digit() || b[j] == b';') {
        j += 1;
    }
    (b.get(j) == Some(&b'm') && j - i <= 16).then_some(j + 1)
}

/// One formatted log line (the formatter writes a whole event at once) with every control
/// character but the final newline and the formatter's own colour codes written as `\xNN`.
pub fn escape_line(line: &[u8]) -> Vec<u8> {
    let body = line.strip_suffix(b"\n").unwrap_or(line);
    let mut out = Vec::with_capacity(line.len() + 8);
    let mut i = 0;
    while i < body.len() {
        let c = body[i];
        if c == 0x1b
            && let Some(end) = sgr_at(body, i)
        {
            out.extend_from_slice(&body[i..end]);
            i = end;
            continue;
        }
        match c {
            b'\n' => out.extend_from_slice(b"\\n"),
            b'\r' => out.extend_from_slice(b"\\r"),
            b'\t' => out.push(b'\t'),
            0..=0x1f | 0x7f => out.extend_from_slice(format!("\\x{c:02x}").as_bytes()),
            _ => out.push(c),
        }
        i += 1;
    }
    if body.len() < line.len() {
        out.push(b'\n');
    }
    out
}

/// Stderr for the log formatter, through [`escape_line`].
pub struct SafeStderr;

impl Write for SafeStderr {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        std::io::stderr().lock().write_all(&escape_line(buf))?;
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for SafeStderrMaker {
    type Writer = SafeStderr;
    fn make_writer(&'a self) -> SafeStderr {
        SafeStderr
    }
}

/// The [`tracing_subscriber::fmt::MakeWriter`] of [`SafeStderr`].
pub struct SafeStderrMaker;

/// Warnings of one kind at most once per interval, with the count of those held back: a flood of
/// bad messages is counted in full (diagnostics) but logged a line a second.
#[derive(Debug)]
pub struct RateLimited {
    every: Duration,
    last: Option<Instant>,
    held: u64,
}

impl RateLimited {
    /// At most one line per `every`.
    pub fn new(every: Duration) -> Self {
        RateLimited {
            every,
            last: None,
            held: 0,
        }
    }

    /// Logs `msg()` as a warning unless one was logged less than the interval ago (then counts it).
    pub fn warn(&mut self, msg: impl FnOnce() -> String) {
        let now = Instant::now();
        if self
            .last
            .is_some_and(|t| now.duration_since(t) < self.every)
        {
            self.held += 1;
            return;
        }
        let held = std::mem::take(&mut self.held);
        if held > 0 {
            tracing::warn!("{} ({held} more like it not logged)", msg());
        } else {
            tracing::warn!("{}", msg());
        }
        self.last = Some(now);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn printable_escapes_and_cuts() {
        assert_eq!(printable("pour kettle", 64), "pour kettle");
        assert_eq!(printable("a\nINFO forged", 64), "a\\nINFO forged");
        assert_eq!(printable("\u{1b}[2J", 64), "\\u{1b}[2J");
        assert_eq!(printable("abcdef", 3), "abc... (3 more characters)");
    }

    #[test]
    fn log_lines_keep_colours_but_not_control_characters() {
        assert_eq!(
            escape_line(b"\x1b[33mWARN\x1b[0m task a\nINFO b\r\x07\n"),
            b"\x1b[33mWARN\x1b[0m task a\\nINFO b\\r\\x07\n".to_vec()
        );
        assert_eq!(escape_line(b"x\x1b]0;t\x07"), b"x\\x1b]0;t\\x07".to_vec());
    }
}
