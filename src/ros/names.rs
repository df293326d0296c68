//! ROS 2 names as rcl and rmw have them: node name, namespace and topic name validation
//! (rmw `validate_node_name.c`, `validate_namespace.c`, `validate_full_topic_name.c`, rcl
//! `validate_topic_name.c`), the expansion of relative, private (`~/`) and substituted (`{node}`)
//! names (rcl `expand_topic_name.c`), remap rules as rcl's lexer and parser read them
//! (`lexer.c`, `arguments.c`) and apply them (`remap.c`: first matching rule wins, node-name
//! prefixes, matches and replacements expanded first), the node-name patterns of params files
//! (rclcpp `parameter_map.cpp`: `/*` one token, `/**` any number) and rcl's logger name.

use std::fmt;

/// rmw's limit on a full topic name (255 less 8 reserved for prefixes such as `rt`).
pub const TOPIC_MAX_LENGTH: usize = 255 - 8;
/// rmw's limit on a namespace.
pub const NAMESPACE_MAX_LENGTH: usize = TOPIC_MAX_LENGTH - 2;
/// rmw's limit on a node name.
pub const NODE_NAME_MAX_LENGTH: usize = 255;

/// Why a name or a ROS argument was refused, in rcl's and rmw's words.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NameError {
    /// A node name breaks rmw's rules.
    #[error("node name '{name}' is invalid: {why}")]
    NodeName {
        /// The name.
        name: String,
        /// rmw's reason.
        why: &'static str,
    },
    /// A namespace breaks rmw's rules.
    #[error("namespace '{name}' is invalid: {why}")]
    Namespace {
        /// The namespace.
        name: String,
        /// rmw's reason.
        why: &'static str,
    },
    /// A topic name breaks rcl's (relative) or rmw's (fully qualified) rules.
    #[error("topic name '{name}' is invalid: {why}")]
    Topic {
        /// The name.
        name: String,
        /// The reason.
        why: String,
    },
    /// A remap rule rcl's parser does not accept.
    #[error("remap rule '{rule}' is invalid: {why}")]
    Remap {
        /// The rule as given after `-r`.
        rule: String,
        /// The reason.
        why: String,
    },
    /// A node-name key of a params file rcl's YAML parser refuses.
    #[error("node name '{name}' of a params file is invalid: {why}")]
    ParamsNode {
        /// The key.
        name: String,
        /// The reason.
        why: String,
    },
}

fn is_alnum(c: u8) -> bool {
    c.is_ascii_alphanumeric()
}

/// Checks a node name as rmw does: `[A-Za-z0-9_]+`, not starting with a digit, at most 255.
pub fn validate_node_name(name: &str) -> Result<(), NameError> {
    let why = if name.is_empty() {
        Some("node name must not be empty")
    } else if !name.bytes().all(|c| is_alnum(c) || c == b'_') {
        Some("node name must not contain characters other than alphanumerics or '_'")
    } else if name.as_bytes()[0].is_ascii_digit() {
        Some("node name must not start with a number")
    } else if name.len() > NODE_NAME_MAX_LENGTH {
        Some("node name length should not exceed 255")
    } else {
        None
    };
    match why {
        Some(why) => Err(NameError::NodeName {
            name: name.into(),
            why,
        }),
        None => Ok(()),
    }
}

/// rmw's checks of a fully qualified name, the reason of the first that fails.
fn full_name_problem(name: &str) -> Option<&'static str> {
    let b = name.as_bytes();
    if b.is_empty() {
        return Some("must not be empty");
    }
    if b[0] != b'/' {
        return Some("must be absolute, it must lead with a '/'");
    }
    if b[b.len() - 1] == b'/' {
        return Some("must not end with a '/'");
    }
    if !b.iter().all(|&c| is_alnum(c) || c == b'_' || c == b'/') {
        return Some("must not contain characters other than alphanumerics, '_', or '/'");
    }
    for w in b.windows(2) {
        if w[0] == b'/' && w[1] == b'/' {
            return Some("must not contain repeated '/'");
        }
        if w[0] == b'/' && w[1].is_ascii_digit() {
            return Some("must not have a token that starts with a number");
        }
    }
    None
}

/// Checks a namespace as rmw does: `/`, or a fully qualified name (absolute, no trailing or
/// repeated `/`, tokens of `[A-Za-z0-9_]` not starting with a digit), at most 245 characters.
pub fn validate_namespace(ns: &str) -> Result<(), NameError> {
    if ns == "/" {
        return Ok(());
    }
    let why = match full_name_problem(ns) {
        Some("must not end with a '/'") => {
            Some("namespace must not end with a '/', unless only a '/'")
        }
        Some(_) if ns.is_empty() => Some("namespace must not be empty"),
        Some(w) => Some(match w {
            "must be absolute, it must lead with a '/'" => {
                "namespace must be absolute, it must lead with a '/'"
            }
            "must not contain repeated '/'" => "namespace must not contain repeated '/'",
            "must not have a token that starts with a number" => {
                "namespace must not have a token that starts with a number"
            }
            _ => "namespace must not contain characters other than alphanumerics, '_', or '/'",
        }),
        None if ns.len() > NAMESPACE_MAX_LENGTH => {
            Some("namespace should not exceed 245 characters")
        }
        None => None,
    };
    match why {
        Some(why) => Err(NameError::Namespace {
            name: ns.into(),
            why,
        }),
        None => Ok(()),
    }
}

/// Checks a fully qualified topic name as rmw does before it reaches DDS.
pub fn validate_full_topic_name(name: &str) -> Result<(), NameError> {
    let why = match full_name_problem(name) {
        Some(w) => format!("topic name {w}"),
        None if name.len() > TOPIC_MAX_LENGTH => {
            format!("topic length should not exceed {TOPIC_MAX_LENGTH}")
        }
        None => return Ok(()),
    };
    Err(NameError::Topic {
        name: name.into(),
        why,
    })
}

/// Checks a topic name as rcl does before expanding it: relative or absolute, `~` only first
/// and followed by `/`, balanced `{substitutions}`, no empty or digit-led tokens.
pub fn validate_topic_name(name: &str) -> Result<(), NameError> {
    let err = |why: &str| {
        Err(NameError::Topic {
            name: name.into(),
            why: why.into(),
        })
    };
    let b = name.as_bytes();
    if b.is_empty() {
        return err("topic name must not be empty");
    }
    if b[0].is_ascii_digit() {
        return err("topic name must not have a token that starts with a number");
    }
    if b[b.len() - 1] == b'/' {
        return err("topic name must not end with a '/'");
    }
    let mut open: Option<usize> = None;
    for (i, &c) in b.iter().enumerate() {
        match c {
            c if is_alnum(c) => {
                if c.is_ascii_digit() && open.is_some_and(|o| o + 1 == i) {
                    return err("a substitution must not start with a number");
                }
            }
            b'_' => {}
            b'/' if open.is_some() => {
                return err("a substitution must not contain '/'");
            }
            b'/' => {}
            b'~' if i != 0 => return err("'~' may only be the first character"),
            b'~' => {}
            b'{' if open.is_some() => return err("substitutions must not be nested"),
            b'{' => open = Some(i),
            b'}' if open.is_none() => return err("unmatched '}'"),
            b'}' => open = None,
            _ => {
                return err(
                    "topic name must not contain characters other than alphanumerics, '_', '~', '{', '}', or '/'",
                );
            }
        }
    }
    if open.is_some() {
        return err("unmatched '{'");
    }
    for (i, w) in b.windows(2).enumerate() {
        if w[0] == b'/' && w[1].is_ascii_digit() {
            return err("topic name must not have a token that starts with a number");
        }
        if i == 0 && w[0] == b'~' && w[1] != b'/' {
            return err("'~' must be followed by '/'");
        }
    }
    Ok(())
}

/// Expands `name` for the node `node` in `ns` as rcl does: `~` is the node's private namespace
/// (`ns/node`), `{node}`, `{ns}` and `{namespace}` are substituted, and a relative result is put
/// under `ns`. The result is not validated as a full name (see [`resolve_topic`]).
pub fn expand_topic_name(name: &str, node: &str, ns: &str) -> Result<String, NameError> {
    validate_topic_name(name)?;
    validate_node_name(node)?;
    validate_namespace(ns)?;
    if name.starts_with('/') && !name.contains('{') {
        return Ok(name.to_string());
    }
    let mut out = match name.strip_prefix('~') {
        Some(rest) if ns == "/" => format!("/{node}{rest}"),
        Some(rest) => format!("{ns}/{node}{rest}"),
        None => name.to_string(),
    };
    while let Some(open) = out.find('{') {
        let close = open
            + out[open..]
                .find('}')
                .expect("validated: braces are balanced");
        let with = match &out[open..=close] {
            "{node}" => node.to_string(),
            "{ns}" | "{namespace}" => ns.to_string(),
            other => {
                return Err(NameError::Topic {
                    name: name.into(),
                    why: format!("unknown substitution: {other}"),
                });
            }
        };
        out.replace_range(open..=close, &with);
    }
    if !out.starts_with('/') {
        out = if ns == "/" {
            format!("/{out}")
        } else {
            format!("{ns}/{out}")
        };
    }
    Ok(out)
}

/// The lexemes of rcl's lexer that the rules use (`rcl/lexer.h`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Lexeme {
    Eof,
    TildeSlash,
    UrlService,
    UrlTopic,
    Colon,
    Node,
    Ns,
    Separator,
    Backref,
    Token,
    Slash,
    WildOne,
    WildMulti,
    Dot,
    /// Text that starts no lexeme (rcl's `RCL_LEXEME_NONE`).
    None,
}

/// The lexeme at the start of `s` and its length, as rcl's state machine finds it. A token
/// matches `(([a-zA-Z](_)?)|_)([0-9a-zA-Z](_)?)*`: no leading digit, no `__`.
fn lex(s: &str) -> (Lexeme, usize) {
    let b = s.as_bytes();
    let Some(&c) = b.first() else {
        return (Lexeme::Eof, 0);
    };
    for (url, lexeme) in [
        ("rosservice://", Lexeme::UrlService),
        ("rostopic://", Lexeme::UrlTopic),
    ] {
        if s.starts_with(url) {
            return (lexeme, url.len());
        }
    }
    match c {
        b'/' => (Lexeme::Slash, 1),
        b'.' => (Lexeme::Dot, 1),
        b'\\' if b.get(1).is_some_and(|d| (b'1'..=b'9').contains(d)) => (Lexeme::Backref, 2),
        b'~' if b.get(1) == Some(&b'/') => (Lexeme::TildeSlash, 2),
        b'*' if b.get(1) == Some(&b'*') => (Lexeme::WildMulti, 2),
        b'*' => (Lexeme::WildOne, 1),
        b':' if b.get(1) == Some(&b'=') => (Lexeme::Separator, 2),
        b':' => (Lexeme::Colon, 1),
        b'_' if b.get(1) == Some(&b'_') => {
            if s.starts_with("__ns") {
                (Lexeme::Ns, 4)
            } else if s.starts_with("__node") || s.starts_with("__name") {
                (Lexeme::Node, 6)
            } else {
                (Lexeme::None, 2)
            }
        }
        c if c == b'_' || c.is_ascii_alphabetic() => {
            // After the first character: alphanumerics, and single underscores between them; an
            // underscore followed by another ends the token (the first one included).
            let mut i = 1;
            let mut after_underscore = c == b'_';
            while i < b.len() {
                if is_alnum(b[i]) {
                    after_underscore = false;
                    i += 1;
                } else if b[i] == b'_' && !after_underscore {
                    after_underscore = true;
                    i += 1;
                } else {
                    break;
                }
            }
            (Lexeme::Token, i)
        }
        _ => (Lexeme::None, 1),
    }
}

/// A cursor over the lexemes of one argument.
struct Lexer<'a> {
    text: &'a str,
    pos: usize,
}

impl<'a> Lexer<'a> {
    fn peek(&self) -> (Lexeme, &'a str) {
        let rest = &self.text[self.pos..];
        let (l, n) = lex(rest);
        (l, &rest[..n])
    }

    fn peek2(&self) -> (Lexeme, Lexeme) {
        let rest = &self.text[self.pos..];
        let (l1, n) = lex(rest);
        (l1, lex(&rest[n..]).0)
    }

    fn accept(&mut self) -> (Lexeme, &'a str) {
        let (l, t) = self.peek();
        self.pos += t.len();
        (l, t)
    }

    fn expect(&mut self, want: Lexeme) -> Option<&'a str> {
        let (l, t) = self.peek();
        (l == want).then(|| {
            self.pos += t.len();
            t
        })
    }

    fn rest(&self) -> &'a str {
        &self.text[self.pos..]
    }
}

/// What a remap rule changes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum RemapKind {
    /// `__node:=NAME` (or `__name:=`): the node's name.
    NodeName(String),
    /// `__ns:=/NS`: the node's namespace.
    Namespace(String),
    /// `FROM:=TO`: a topic and/or service name (`rostopic://` or `rosservice://` narrow it).
    Name {
        /// Applies to topics.
        topic: bool,
        /// Applies to services.
        service: bool,
        /// The match side, expanded before comparing.
        from: String,
        /// The replacement, expanded after matching.
        to: String,
    },
}

/// One `-r` rule as rcl parses it: an optional `node:` prefix and what it changes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RemapRule {
    /// `NODE:` prefix: the rule applies only to the node of that name.
    pub node: Option<String>,
    /// What the rule changes.
    pub kind: RemapKind,
}

impl RemapRule {
    /// Parses a rule as rcl's `_rcl_parse_remap_rule` does (`-r` argument).
    pub fn parse(rule: &str) -> Result<RemapRule, NameError> {
        let bad = |why: &str| NameError::Remap {
            rule: rule.into(),
            why: why.into(),
        };
        let mut lx = Lexer { text: rule, pos: 0 };
        let mut node = None;
        if lx.peek2() == (Lexeme::Token, Lexeme::Colon) {
            node = Some(lx.accept().1.to_string());
            lx.accept();
        }
        let kind = match lx.peek().0 {
            Lexeme::Node => {
                lx.accept();
                lx.expect(Lexeme::Separator)
                    .ok_or_else(|| bad("expected ':=' after __node"))?;
                let name = lx.expect(Lexeme::Token).ok_or_else(|| {
                    bad(&format!(
                        "the node name '{}' is not a valid name token",
                        lx.rest()
                    ))
                })?;
                RemapKind::NodeName(name.to_string())
            }
            Lexeme::Ns => {
                lx.accept();
                lx.expect(Lexeme::Separator)
                    .ok_or_else(|| bad("expected ':=' after __ns"))?;
                let start = lx.pos;
                if lx.expect(Lexeme::Slash).is_none() {
                    return Err(bad(&format!(
                        "the namespace '{}' is not fully qualified (it must start with '/')",
                        lx.rest()
                    )));
                }
                // Tokens and slashes; a trailing slash parses (rmw refuses it later).
                while lx.expect(Lexeme::Token).is_some() && lx.expect(Lexeme::Slash).is_some() {}
                if lx.peek().0 != Lexeme::Eof {
                    return Err(bad(&format!(
                        "the namespace '{}' is not a fully qualified name (tokens of letters, digits and '_' separated by '/', none starting with a digit)",
                        &rule[start..]
                    )));
                }
                RemapKind::Namespace(rule[start..].to_string())
            }
            _ => {
                let (topic, service) = match lx.peek().0 {
                    Lexeme::UrlTopic => {
                        lx.accept();
                        (true, false)
                    }
                    Lexeme::UrlService => {
                        lx.accept();
                        (false, true)
                    }
                    _ => (true, true),
                };
                let from = parse_name(&mut lx, Lexeme::Separator).map_err(|w| bad(&w))?;
                lx.expect(Lexeme::Separator)
                    .ok_or_else(|| bad("expected FROM:=TO"))?;
                let to = parse_name(&mut lx, Lexeme::Eof).map_err(|w| bad(&w))?;
                RemapKind::Name {
                    topic,
                    service,
                    from,
                    to,
                }
            }
        };
        if lx.peek().0 != Lexeme::Eof {
            return Err(bad(&format!("unexpected '{}' at the end", lx.rest())));
        }
        Ok(RemapRule { node, kind })
    }
}

/// Parses `[~/|/] token (/ token)*` up to the lexeme `end`, as rcl's match and replacement
/// parsers do (wildcards and back-references are "not implemented" there too).
fn parse_name(lx: &mut Lexer, end: Lexeme) -> Result<String, String> {
    let start = lx.pos;
    if matches!(lx.peek().0, Lexeme::TildeSlash | Lexeme::Slash) {
        lx.accept();
    }
    loop {
        match lx.peek() {
            (Lexeme::Token, _) => {
                lx.accept();
            }
            (Lexeme::WildOne | Lexeme::WildMulti, _) => {
                return Err("wildcards ('*', '**') are not implemented in remap rules".into());
            }
            (Lexeme::Backref, _) => return Err("back-references are not implemented".into()),
            (Lexeme::Eof, _) if end == Lexeme::Separator => {
                return Err("expected FROM:=TO".into());
            }
            (_, t) => {
                return Err(format!(
                    "'{}' is not a name token (letters, digits and single '_', not starting with a digit)",
                    if t.is_empty() { lx.rest() } else { t }
                ));
            }
        }
        let (l, _) = lx.peek();
        if l == end {
            break;
        }
        if l == Lexeme::Eof {
            return Err("expected FROM:=TO".into());
        }
        if lx.expect(Lexeme::Slash).is_none() {
            return Err(format!("unexpected '{}'", lx.rest()));
        }
    }
    Ok(lx.text[start..lx.pos].to_string())
}

/// Parses a `--log-level` argument as rcl does: `LEVEL`, or `LOGGER:=LEVEL`.
pub fn parse_log_level(arg: &str) -> Result<(Option<String>, LogLevel), String> {
    match arg.split_once(":=") {
        Some(("", _)) => Err(format!("'{arg}': the logger name is empty")),
        Some((name, level)) => Ok((Some(name.to_string()), LogLevel::parse(level)?)),
        None => Ok((None, LogLevel::parse(arg)?)),
    }
}

/// An rcutils severity.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum LogLevel {
    /// `unset`: inherit the parent logger's level.
    Unset,
    /// `debug`.
    Debug,
    /// `info`.
    Info,
    /// `warn` (or `warning`).
    Warn,
    /// `error`.
    Error,
    /// `fatal`.
    Fatal,
}

impl LogLevel {
    /// rcutils' `severity_level_from_string`: the names, in any case.
    pub fn parse(s: &str) -> Result<LogLevel, String> {
        Ok(match s.to_ascii_uppercase().as_str() {
            "UNSET" => LogLevel::Unset,
            "DEBUG" => LogLevel::Debug,
            "INFO" => LogLevel::Info,
            "WARN" | "WARNING" => LogLevel::Warn,
            "ERROR" => LogLevel::Error,
            "FATAL" => LogLevel::Fatal,
            _ => {
                return Err(format!(
                    "'{s}' is not a severity level (unset, debug, info, warn, error, fatal)"
                ));
            }
        })
    }

    /// The `tracing` filter of the level (fatal messages are logged as errors here).
    pub fn filter(self) -> &'static str {
        match self {
            LogLevel::Unset | LogLevel::Info => "info",
            LogLevel::Debug => "debug",
            LogLevel::Warn => "warn",
            LogLevel::Error | LogLevel::Fatal => "error",
        }
    }
}

impl fmt::Display for LogLevel {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str(match self {
            LogLevel::Unset => "unset",
            LogLevel::Debug => "debug",
            LogLevel::Info => "info",
            LogLevel::Warn => "warn",
            LogLevel::Error => "error",
            LogLevel::Fatal => "fatal",
        })
    }
}

/// The node's name and namespace after the remap rules, and its topic rules.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Names {
    /// The node's name (`__node` remapped).
    pub node: String,
    /// The node's namespace (`__ns` remapped), absolute.
    pub namespace: String,
    /// The `-r` rules in command-line order.
    pub rules: Vec<RemapRule>,
}

impl Names {
    /// Applies `rules` to the node `node` in `namespace` as rcl_node_init does: the first
    /// `__node` rule whose prefix is absent or names `node`, then the first `__ns` rule whose
    /// prefix is absent or names the new name; both results validated by rmw's rules.
    pub fn new(node: &str, namespace: &str, rules: Vec<RemapRule>) -> Result<Names, NameError> {
        let applies = |r: &RemapRule, name: &str| r.node.as_deref().is_none_or(|n| n == name);
        let name = rules
            .iter()
            .filter(|r| applies(r, node))
            .find_map(|r| match &r.kind {
                RemapKind::NodeName(n) => Some(n.clone()),
                _ => None,
            })
            .unwrap_or_else(|| node.to_string());
        let ns = rules
            .iter()
            .filter(|r| applies(r, &name))
            .find_map(|r| match &r.kind {
                RemapKind::Namespace(n) => Some(n.clone()),
                _ => None,
            })
            .unwrap_or_else(|| namespace.to_string());
        validate_node_name(&name)?;
        validate_namespace(&ns)?;
        Ok(Names {
            node: name,
            namespace: ns,
            rules,
        })
    }

    /// The fully qualified node name, e.g. `/arm1/anticipator`.
    pub fn fqn(&self) -> String {
        if self.namespace == "/" {
            format!("/{}", self.node)
        } else {
            format!("{}/{}", self.namespace, self.node)
        }
    }

    /// rcl's logger name: the namespace's tokens and the name joined by '.', e.g.
    /// `arm1.anticipator` (just the name in the root namespace).
    pub fn logger_name(&self) -> String {
        self.fqn().trim_start_matches('/').replace('/', ".")
    }

    /// Resolves a topic name as rcl_node_resolve_name does: expanded for this node, then the
    /// first topic rule (for this node) whose expanded match equals it replaces it with its
    /// expanded replacement; the result must be a valid fully qualified name.
    pub fn resolve_topic(&self, name: &str) -> Result<String, NameError> {
        let expanded = expand_topic_name(name, &self.node, &self.namespace)?;
        let rule = self.rules.iter().find_map(|r| match &r.kind {
            RemapKind::Name {
                topic: true,
                from,
                to,
                ..
            } if r.node.as_deref().is_none_or(|n| n == self.node)
                && expand_topic_name(from, &self.node, &self.namespace)
                    .is_ok_and(|f| f == expanded) =>
            {
                Some(to)
            }
            _ => None,
        });
        let out = match rule {
            Some(to) => expand_topic_name(to, &self.node, &self.namespace)?,
            None => expanded,
        };
        validate_full_topic_name(&out)?;
        Ok(out)
    }
}

/// Checks a node-name key of a params file as rcl's YAML parser does (`_validate_name`): `/**`
/// and `/*` alone, else a namespace whose tokens may be `*` or `**` and a node name that may be
/// `*` or `**`.
pub fn validate_params_node_name(key: &str) -> Result<(), NameError> {
    if key == "/**" || key == "/*" {
        return Ok(());
    }
    let bad = |why: String| NameError::ParamsNode {
        name: key.into(),
        why,
    };
    let (ns, node) = match key.rfind('/') {
        Some(i) => (Some(&key[..i]), &key[i + 1..]),
        None => (None, key),
    };
    if let Some(ns) = ns {
        let ns = ns.strip_prefix('/').unwrap_or(ns);
        if !ns.is_empty() {
            for tok in ns.split('/') {
                if tok.is_empty() {
                    return Err(bad("it contains a repeated '/'".into()));
                }
                if tok != "*" && tok != "**" {
                    validate_namespace(&format!("/{tok}")).map_err(|e| bad(e.to_string()))?;
                }
            }
        }
    }
    if node != "*" && node != "**" {
        validate_node_name(node).map_err(|e| bad(e.to_string()))?;
    }
    Ok(())
}

/// One element of a node-name pattern once rclcpp has rewritten it into a regular expression.
#[derive(Clone, Copy, Debug)]
enum Pat {
    Lit(u8),
    /// `/*` -> `(/\w+)`.
    One,
    /// `/**` -> `(/\w+)*`.
    Many,
}

/// Whether the params-file node name `key` applies to the node `fqn`, as rclcpp decides it: a
/// leading `/` is added, `/*` stands for one `/token` and `/**` for any number (none included),
/// and the whole name must match. `sight_node` applies only to `/sight_node`, `/**` to every
/// node, `/arm1/*` to every node directly in `/arm1`.
pub fn params_node_matches(key: &str, fqn: &str) -> bool {
    let key = if key.starts_with('/') {
        key.to_string()
    } else {
        format!("/{key}")
    };
    let b = key.as_bytes();
    let mut pats = Vec::new();
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'/' && b.get(i + 1) == Some(&b'*') {
            if b.get(i + 2) == Some(&b'*') {
                pats.push(Pat::Many);
                i += 3;
            } else {
                pats.push(Pat::One);
                i += 2;
            }
        } else if b[i] == b'*' {
            // Any other '*' is a pattern rcl's parser refuses: it matches nothing here.
            return false;
        } else {
            pats.push(Pat::Lit(b[i]));
            i += 1;
        }
    }
    fn word(c: u8) -> bool {
        c.is_ascii_alphanumeric() || c == b'_'
    }
    /// The ends of one `/\w+` from `at` in `s`.
    fn segment_ends(s: &[u8], at: usize) -> impl Iterator<Item = usize> + '_ {
        let ok = s.get(at) == Some(&b'/');
        let mut end = at + 1;
        let mut ends = Vec::new();
        if ok {
            while end < s.len() && word(s[end]) {
                end += 1;
                ends.push(end);
            }
        }
        ends.into_iter()
    }
    fn go(p: &[Pat], s: &[u8], at: usize) -> bool {
        match p.first() {
            None => at == s.len(),
            Some(Pat::Lit(c)) => s.get(at) == Some(c) && go(&p[1..], s, at + 1),
            Some(Pat::One) => segment_ends(s, at).any(|e| go(&p[1..], s, e)),
            Some(Pat::Many) => go(&p[1..], s, at) || segment_ends(s, at).any(|e| go(p, s, e)),
        }
    }
    go(&pats, fqn.as_bytes(), 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(node: &str, ns: &str, rules: &[&str]) -> Result<Names, NameError> {
        let rules = rules
            .iter()
            .map(|r| RemapRule::parse(r))
            .collect::<Result<Vec<_>, _>>()?;
        Names::new(node, ns, rules)
    }

    #[test]
    fn expansion_follows_rcl() {
        // rcl's test_expand_topic_name cases.
        let e = |n: &str, node: &str, ns: &str| expand_topic_name(n, node, ns).unwrap();
        assert_eq!(e("ping", "my_node", "/my_ns"), "/my_ns/ping");
        assert_eq!(e("ping", "my_node", "/"), "/ping");
        assert_eq!(e("/ping", "my_node", "/my_ns"), "/ping");
        assert_eq!(e("~", "my_node", "/my_ns"), "/my_ns/my_node");
        assert_eq!(e("~/ping", "my_node", "/my_ns"), "/my_ns/my_node/ping");
        assert_eq!(e("~/ping", "my_node", "/"), "/my_node/ping");
        assert_eq!(
            e("{node}/chatter", "my_node", "/my_ns"),
            "/my_ns/my_node/chatter"
        );
        assert_eq!(e("{ns}/chatter", "my_node", "/my_ns"), "/my_ns/chatter");
        assert!(expand_topic_name("{bogus}", "n", "/").is_err());
        assert!(expand_topic_name("~ping", "n", "/").is_err());
        assert!(expand_topic_name("7ping", "n", "/").is_err());
        assert!(expand_topic_name("ping/", "n", "/").is_err());
    }

    #[test]
    fn remap_rules_parse_as_rcl_parses_them() {
        let p = |r: &str| RemapRule::parse(r);
        assert_eq!(
            p("__ns:=/arm1").unwrap().kind,
            RemapKind::Namespace("/arm1".into())
        );
        assert_eq!(
            p("__node:=anticipator").unwrap().kind,
            RemapKind::NodeName("anticipator".into())
        );
        assert_eq!(
            p("__name:=anticipator").unwrap().kind,
            RemapKind::NodeName("anticipator".into())
        );
        let r = p("sight_node:__ns:=/arm2/left").unwrap();
        assert_eq!(r.node.as_deref(), Some("sight_node"));
        assert_eq!(r.kind, RemapKind::Namespace("/arm2/left".into()));
        let r = p("rostopic://image:=~/image").unwrap();
        assert_eq!(
            r.kind,
            RemapKind::Name {
                topic: true,
                service: false,
                from: "image".into(),
                to: "~/image".into()
            }
        );
        assert!(p("/").is_err());
        assert!(
            p("__ns:=arm1")
                .unwrap_err()
                .to_string()
                .contains("fully qualified")
        );
        assert!(p("__ns:=/2arm").is_err());
        assert!(p("__node:=2nd").is_err());
        assert!(p("__node:=a/b").is_err());
        assert!(p("__bogus:=x").is_err());
        assert!(p("foo:=").is_err());
        assert!(p(":=bar").is_err());
        assert!(p("foo:=bar baz").is_err());
        assert!(
            p("foo/*:=bar")
                .unwrap_err()
                .to_string()
                .contains("wildcards")
        );
        assert!(
            p("foo:=\\1")
                .unwrap_err()
                .to_string()
                .contains("back-references")
        );
        assert!(p("foo__bar:=baz").is_err());
        // A trailing slash parses, as in rcl; rmw refuses the namespace.
        assert_eq!(
            p("__ns:=/arm1/").unwrap().kind,
            RemapKind::Namespace("/arm1/".into())
        );
        assert!(names("sight_node", "/", &["__ns:=/arm1/"]).is_err());
    }

    #[test]
    fn names_and_remaps_resolve_as_rcl_resolves_them() {
        let n = names(
            "sight_node",
            "/",
            &["__ns:=/arm1", "__node:=anticipator", "image:=/cam/image"],
        )
        .unwrap();
        assert_eq!(n.fqn(), "/arm1/anticipator");
        assert_eq!(n.logger_name(), "arm1.anticipator");
        assert_eq!(n.resolve_topic("image").unwrap(), "/cam/image");
        assert_eq!(n.resolve_topic("/arm1/image").unwrap(), "/cam/image");
        assert_eq!(n.resolve_topic("task").unwrap(), "/arm1/task");
        assert_eq!(n.resolve_topic("~/out").unwrap(), "/arm1/anticipator/out");
        assert_eq!(n.resolve_topic("/diagnostics").unwrap(), "/diagnostics");
        // The first matching rule wins; a rule for another node does not apply.
        let n = names("n", "/", &["other:a:=/x", "a:=/y", "a:=/z"]).unwrap();
        assert_eq!(n.resolve_topic("a").unwrap(), "/y");
        // A node-name prefix on __ns names the node after its rename.
        let n = names("n", "/", &["__node:=m", "n:__ns:=/no", "m:__ns:=/yes"]).unwrap();
        assert_eq!(n.fqn(), "/yes/m");
        // Service-only rules leave topics alone.
        let n = names("n", "/", &["rosservice://a:=/b"]).unwrap();
        assert_eq!(n.resolve_topic("a").unwrap(), "/a");
    }

    #[test]
    fn params_node_names_match_as_rclcpp_matches_them() {
        let m = params_node_matches;
        assert!(m("/**", "/arm1/anticipator"));
        assert!(m("/**", "/sight_node"));
        assert!(m("sight_node", "/sight_node"));
        assert!(!m("anticipator", "/arm1/anticipator"));
        assert!(m("/arm1/anticipator", "/arm1/anticipator"));
        assert!(m("arm1/anticipator", "/arm1/anticipator"));
        assert!(m("/arm1/*", "/arm1/anticipator"));
        assert!(!m("/arm1/*", "/arm1/x/anticipator"));
        assert!(m("/arm1/**", "/arm1/x/anticipator"));
        assert!(m("/**/anticipator", "/arm1/anticipator"));
        assert!(m("/**/anticipator", "/anticipator"));
        assert!(m("/*/anticipator", "/arm1/anticipator"));
        assert!(!m("/*/anticipator", "/anticipator"));
        assert!(!m("/other", "/sight_node"));
        assert!(validate_params_node_name("/arm1/*").is_ok());
        assert!(validate_params_node_name("/**/camera").is_ok());
        assert!(validate_params_node_name("bad-name").is_err());
        assert!(validate_params_node_name("/a//b").is_err());
    }

    #[test]
    fn validation_names_the_rule() {
        let e = validate_node_name("my-node").unwrap_err().to_string();
        assert!(
            e.contains("'my-node'") && e.contains("alphanumerics"),
            "{e}"
        );
        let e = validate_namespace("/a//b").unwrap_err().to_string();
        assert!(e.contains("repeated"), "{e}");
        let e = validate_full_topic_name("/a/1b").unwrap_err().to_string();
        assert!(e.contains("number"), "{e}");
        assert!(parse_log_level("debug").is_ok());
        assert_eq!(
            parse_log_level("arm1.anticipator:=WARN").unwrap(),
            (Some("arm1.anticipator".into()), LogLevel::Warn)
        );
        assert!(parse_log_level("loud").is_err());
        assert!(parse_log_level(":=info").is_err());
    }
}
