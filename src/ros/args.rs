//! The words after `--ros-args`, read as rcl's `rcl_parse_arguments` reads them (`-p`/`--param`,
//! `-r`/`--remap`, `--params-file`, `--log-level`, `-e`/`--enclave`, the `--enable-`/`--disable-`
//! log switches, `--ros-args` again and the `--` end token), and ROS 2 params files as
//! rcl_yaml_param_parser reads them (node-name keys, nested namespaces, `ros__parameters`,
//! nested parameter names joined by `.`).
//!
//! Parameters are kept as rcl keeps them: one entry per node-name key in order of first
//! appearance, a later value of the same parameter under the same key replacing the earlier
//! one (`-p` rules go under `/**`, `-p NODE:NAME:=V` under `NODE`); rclcpp then applies every
//! entry whose key matches the node's fully qualified name, in entry order.

use super::names::{
    LogLevel, RemapRule, params_node_matches, parse_log_level, validate_params_node_name,
};
use anyhow::{Context, Result, anyhow, bail};
use std::path::Path;

/// One parameter value and where it came from.
#[derive(Clone, Debug, PartialEq)]
pub struct Override {
    /// The parameter name (nested names joined by `.`).
    pub name: String,
    /// The value, typed as rcl types it.
    pub value: serde_yaml::Value,
    /// Where it was given, for error messages (`-p steps:=3`, `p.yaml`).
    pub source: String,
}

/// Parameter overrides by node-name key, in rcl's order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Overrides {
    /// `(node-name key, its parameters)` in order of the key's first appearance.
    pub entries: Vec<(String, Vec<Override>)>,
}

impl Overrides {
    /// Adds `o` under `key`, replacing an earlier value of the same name under the same key.
    pub fn add(&mut self, key: &str, o: Override) {
        let i = match self.entries.iter().position(|(k, _)| k == key) {
            Some(i) => i,
            None => {
                self.entries.push((key.to_string(), Vec::new()));
                self.entries.len() - 1
            }
        };
        let list = &mut self.entries[i].1;
        match list.iter_mut().find(|x| x.name == o.name) {
            Some(x) => *x = o,
            None => list.push(o),
        }
    }

    /// The overrides that apply to the node `fqn`, in the order rclcpp applies them (a later
    /// one wins), each with whether its key names the node exactly (no wildcard).
    pub fn for_node(&self, fqn: &str) -> Vec<(&Override, bool)> {
        self.entries
            .iter()
            .filter(|(k, _)| params_node_matches(k, fqn))
            .flat_map(|(k, list)| {
                let exact = !k.contains('*');
                list.iter().map(move |o| (o, exact))
            })
            .collect()
    }

    /// The node-name keys, for messages.
    pub fn keys(&self) -> Vec<&str> {
        self.entries.iter().map(|(k, _)| k.as_str()).collect()
    }
}

/// `--log-level` settings: the default level and per-logger levels, in order.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LogLevels {
    /// `--log-level LEVEL` (the last one wins).
    pub default: Option<LogLevel>,
    /// `--log-level NAME:=LEVEL`.
    pub loggers: Vec<(String, LogLevel)>,
}

impl LogLevels {
    /// The level of `logger` as rcutils resolves it: its own setting, else its nearest
    /// ancestor's (`a.b` for `a.b.c`), else the default; `unset` settings are skipped.
    pub fn level_of(&self, logger: &str) -> Option<LogLevel> {
        let mut name = logger;
        loop {
            if let Some((_, l)) = self
                .loggers
                .iter()
                .rev()
                .find(|(n, l)| n == name && *l != LogLevel::Unset)
            {
                return Some(*l);
            }
            match name.rfind('.') {
                Some(i) => name = &name[..i],
                None => break,
            }
        }
        self.default.filter(|l| *l != LogLevel::Unset)
    }
}

/// Everything `--ros-args` said.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RosArgs {
    /// `-r` rules in order.
    pub rules: Vec<RemapRule>,
    /// `-p` rules and params files, merged as rcl merges them.
    pub overrides: Overrides,
    /// The params files read, in order.
    pub params_files: Vec<String>,
    /// `--log-level`.
    pub log_levels: LogLevels,
    /// `-e`/`--enclave` (the last one wins).
    pub enclave: Option<String>,
    /// `--disable-stdout-logs` turns the console log off.
    pub stdout_logs: bool,
    /// `--disable-rosout-logs` / `--enable-rosout-logs` (rcl's default: enabled).
    pub rosout_logs: bool,
}

impl RosArgs {
    /// Parses the words of `--ros-args ... [--]` as rcl does. Words outside a `--ros-args`
    /// section are not ROS arguments and are refused (sight takes no other words there).
    pub fn parse(words: &[String]) -> Result<RosArgs> {
        let mut a = RosArgs {
            stdout_logs: true,
            rosout_logs: true,
            ..RosArgs::default()
        };
        // clap hands over the words after `--ros-args`, so they start inside a ROS section.
        let mut in_ros = true;
        let mut it = words.iter().map(String::as_str);
        while let Some(w) = it.next() {
            if !in_ros {
                if w == "--ros-args" {
                    in_ros = true;
                    continue;
                }
                bail!("unexpected argument '{w}' after '--' (sight takes only ROS arguments here)");
            }
            let mut value = |what: &str| {
                it.next()
                    .ok_or_else(|| anyhow!("couldn't parse trailing {w} flag: no {what} given"))
            };
            match w {
                "--ros-args" => {}
                "--" => in_ros = false,
                "-p" | "--param" => {
                    let rule = value("parameter rule (NAME:=VALUE)")?;
                    a.add_param_rule(rule)
                        .with_context(|| format!("couldn't parse parameter rule '{w} {rule}'"))?;
                }
                "-r" | "--remap" => {
                    let rule = value("remap rule (FROM:=TO)")?;
                    a.rules
                        .push(RemapRule::parse(rule).map_err(|e| anyhow!("{w} {rule}: {e}"))?);
                }
                "--params-file" => {
                    let f = value("file")?;
                    read_params_file(Path::new(f), &mut a.overrides)?;
                    a.params_files.push(f.to_string());
                }
                "--log-level" => {
                    let l = value("log level")?;
                    match parse_log_level(l).map_err(|e| anyhow!("--log-level {l}: {e}"))? {
                        (None, level) => a.log_levels.default = Some(level),
                        (Some(name), level) => a.log_levels.loggers.push((name, level)),
                    }
                }
                "-e" | "--enclave" => {
                    let e = value("enclave")?;
                    super::security::check_enclave_name(e)?;
                    a.enclave = Some(e.to_string());
                }
                "--enable-stdout-logs" => a.stdout_logs = true,
                "--disable-stdout-logs" => a.stdout_logs = false,
                "--enable-rosout-logs" => a.rosout_logs = true,
                "--disable-rosout-logs" => a.rosout_logs = false,
                // sight writes no log files (rcl's external logging library is what these switch).
                "--enable-external-lib-logs" | "--disable-external-lib-logs" => {}
                "--log-file-name" | "--log-config-file" => bail!(
                    "ROS argument '{w}' is not supported: sight logs to the console (and its log level is --log-level)"
                ),
                other => bail!(
                    "unknown ROS argument '{other}' (-p, -r, --params-file, --log-level, -e/--enclave, --enable/--disable-stdout-logs, --enable/--disable-rosout-logs)"
                ),
            }
        }
        Ok(a)
    }

    /// `NAME:=VALUE` or `NODE:NAME:=VALUE`, as rcl's `_rcl_parse_param_rule` splits it.
    fn add_param_rule(&mut self, rule: &str) -> Result<()> {
        let (lhs, value) = rule
            .split_once(":=")
            .ok_or_else(|| anyhow!("it is not NAME:=VALUE"))?;
        let (node, name) = match lhs.split_once(':') {
            Some((node, name)) => {
                super::names::validate_node_name(node)?;
                (node.to_string(), name)
            }
            None => ("/**".to_string(), lhs),
        };
        // rcl: tokens (and '/') separated by '.'; wildcards "are not implemented".
        if name.is_empty()
            || name.contains('*')
            || name.split('.').any(|t| {
                t.is_empty()
                    || !t
                        .bytes()
                        .all(|c| c.is_ascii_alphanumeric() || c == b'_' || c == b'/')
            })
        {
            bail!(
                "'{name}' is not a parameter name (tokens of letters, digits and '_' joined by '.')"
            );
        }
        self.overrides.add(
            &node,
            Override {
                name: name.to_string(),
                value: rcl_value(value)?,
                source: format!("-p {rule}"),
            },
        );
        Ok(())
    }
}

/// Types a `-p` value as rcl does (`rcl_parse_yaml_value`, parse.c `get_value`): a quoted
/// scalar is a string; a plain one is a bool (`true`, `yes`, `on`, `y` in their cases, and the
/// negatives), an integer (`strtoll` base 0: decimal, `0x` hex, `0` octal), a double (`strtod`,
/// `.inf`, `.nan`), else a string. Sequences and maps are YAML.
pub fn rcl_value(text: &str) -> Result<serde_yaml::Value> {
    use serde_yaml::Value;
    let t = text.trim();
    if t.starts_with('[') || t.starts_with('{') || t.starts_with('\'') || t.starts_with('"') {
        return serde_yaml::from_str(t).map_err(|e| anyhow!("value '{text}' is not YAML: {e}"));
    }
    const TRUE: [&str; 11] = [
        "Y", "y", "yes", "Yes", "YES", "true", "True", "TRUE", "on", "On", "ON",
    ];
    const FALSE: [&str; 11] = [
        "N", "n", "no", "No", "NO", "false", "False", "FALSE", "off", "Off", "OFF",
    ];
    if TRUE.contains(&t) {
        return Ok(Value::Bool(true));
    }
    if FALSE.contains(&t) {
        return Ok(Value::Bool(false));
    }
    if let Some(i) = strtoll(t) {
        return Ok(Value::Number(i.into()));
    }
    let special = [
        ".nan", ".NaN", ".NAN", ".inf", ".Inf", ".INF", "+.inf", "+.Inf", "+.INF",
    ];
    if special.contains(&t) || ["-.inf", "-.Inf", "-.INF"].contains(&t) {
        let v = if t.to_ascii_lowercase().contains("nan") {
            f64::NAN
        } else if t.starts_with('-') {
            f64::NEG_INFINITY
        } else {
            f64::INFINITY
        };
        return Ok(Value::Number(v.into()));
    }
    if let Ok(f) = t.parse::<f64>() {
        return Ok(Value::Number(f.into()));
    }
    Ok(Value::String(t.to_string()))
}

/// C's `strtoll(s, &end, 0)` when it consumes all of `s` without overflow.
fn strtoll(s: &str) -> Option<i64> {
    let (neg, digits) = match s.as_bytes().first()? {
        b'-' => (true, &s[1..]),
        b'+' => (false, &s[1..]),
        _ => (false, s),
    };
    let (radix, body) = if let Some(h) = digits.strip_prefix("0x").or(digits.strip_prefix("0X")) {
        (16, h)
    } else if digits.len() > 1 && digits.starts_with('0') {
        (8, &digits[1..])
    } else {
        (10, digits)
    };
    if body.is_empty() || !body.chars().all(|c| c.is_digit(radix)) {
        return None;
    }
    let v = i128::from_str_radix(body, radix).ok()?;
    i64::try_from(if neg { -v } else { v }).ok()
}

/// Reads a ROS 2 params file into `out`, as rcl_yaml_param_parser does: keys above
/// `ros__parameters` form the node name (nested keys joined by `/`), every node-name key is
/// validated, nested parameter maps give `a.b` names. Sections for other nodes are kept (and
/// later ignored), never an error.
pub fn read_params_file(path: &Path, out: &mut Overrides) -> Result<()> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read params file {}", path.display()))?;
    let doc: serde_yaml::Value =
        serde_yaml::from_str(&text).map_err(|e| anyhow!("{}: not YAML: {e}", path.display()))?;
    let source = path.display().to_string();
    match &doc {
        serde_yaml::Value::Null => Ok(()),
        serde_yaml::Value::Mapping(m) => node_level(m, "", &source, out),
        _ => bail!("{source}: a params file is a map of node names"),
    }
}

fn key_text<'a>(k: &'a serde_yaml::Value, source: &str) -> Result<std::borrow::Cow<'a, str>> {
    Ok(match k {
        serde_yaml::Value::String(s) => s.as_str().into(),
        serde_yaml::Value::Number(n) => n.to_string().into(),
        serde_yaml::Value::Bool(b) => b.to_string().into(),
        _ => bail!("{source}: a key is not text"),
    })
}

fn node_level(m: &serde_yaml::Mapping, ns: &str, source: &str, out: &mut Overrides) -> Result<()> {
    for (k, v) in m {
        let key = key_text(k, source)?;
        if key.starts_with("ros__parameters") {
            if ns.is_empty() {
                bail!("{source}: there are no node names before ros__parameters");
            }
            validate_params_node_name(ns).map_err(|e| anyhow!("{source}: {e}"))?;
            let params = match v {
                serde_yaml::Value::Mapping(p) => p,
                serde_yaml::Value::Null => continue,
                _ => bail!("{source}: ros__parameters of '{ns}' is not a map"),
            };
            // Register the key even when empty, as rcl does.
            if !out.entries.iter().any(|(k, _)| k == ns) {
                out.entries.push((ns.to_string(), Vec::new()));
            }
            param_level(params, "", ns, source, out)?;
        } else {
            let sub = match v {
                serde_yaml::Value::Mapping(sub) => sub,
                _ => bail!("{source}: '{key}' has a value before ros__parameters"),
            };
            let joined = if ns.is_empty() {
                key.to_string()
            } else if ns.ends_with('/') {
                format!("{ns}{key}")
            } else {
                format!("{ns}/{key}")
            };
            node_level(sub, &joined, source, out)?;
        }
    }
    Ok(())
}

fn param_level(
    m: &serde_yaml::Mapping,
    prefix: &str,
    node: &str,
    source: &str,
    out: &mut Overrides,
) -> Result<()> {
    for (k, v) in m {
        let key = key_text(k, source)?;
        let name = if prefix.is_empty() {
            key.to_string()
        } else {
            format!("{prefix}.{key}")
        };
        match v {
            serde_yaml::Value::Mapping(sub) => param_level(sub, &name, node, source, out)?,
            _ => out.add(
                node,
                Override {
                    name,
                    value: v.clone(),
                    source: format!("{source} ('{node}')"),
                },
            ),
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_yaml::Value;

    fn words(a: &[&str]) -> Vec<String> {
        a.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn values_are_typed_as_rcl_types_them() {
        assert_eq!(rcl_value("true").unwrap(), Value::Bool(true));
        assert_eq!(rcl_value("Yes").unwrap(), Value::Bool(true));
        assert_eq!(rcl_value("off").unwrap(), Value::Bool(false));
        assert_eq!(rcl_value("42").unwrap(), Value::Number(42.into()));
        assert_eq!(rcl_value("0x10").unwrap(), Value::Number(16.into()));
        assert_eq!(rcl_value("010").unwrap(), Value::Number(8.into()));
        assert_eq!(rcl_value("-3").unwrap(), Value::Number((-3).into()));
        assert_eq!(rcl_value("0.5").unwrap(), Value::Number(0.5.into()));
        assert_eq!(rcl_value("1e3").unwrap(), Value::Number(1000.0.into()));
        assert_eq!(rcl_value("'true'").unwrap(), Value::String("true".into()));
        assert_eq!(rcl_value("ddim").unwrap(), Value::String("ddim".into()));
        assert_eq!(rcl_value("/a/b").unwrap(), Value::String("/a/b".into()));
    }

    #[test]
    fn later_values_replace_earlier_ones_per_key_and_keys_keep_their_first_place() {
        // rcl: a file's /** entry comes first, its sight_node entry second; a later -p (under
        // /**) changes the first entry, so the file's sight_node value still wins.
        let dir = std::env::temp_dir().join(format!("sight-args-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("p.yaml");
        std::fs::write(
            &f,
            "/**:\n  ros__parameters:\n    steps: 3\nsight_node:\n  ros__parameters:\n    steps: 4\nother:\n  ros__parameters:\n    steps: 9\n",
        )
        .unwrap();
        let a = RosArgs::parse(&words(&[
            "--params-file",
            f.to_str().unwrap(),
            "-p",
            "steps:=5",
        ]))
        .unwrap();
        let got: Vec<_> = a
            .overrides
            .for_node("/sight_node")
            .into_iter()
            .map(|(o, exact)| (o.value.as_i64().unwrap(), exact))
            .collect();
        assert_eq!(got, vec![(5, false), (4, true)]);
        assert!(
            a.overrides
                .for_node("/arm1/anticipator")
                .iter()
                .all(|(o, _)| o.value.as_i64() == Some(5))
        );
        // Nested node namespaces and parameter maps.
        std::fs::write(
            &f,
            "arm1:\n  anticipator:\n    ros__parameters:\n      steps: 6\n      qos:\n        depth: 2\n",
        )
        .unwrap();
        let mut o = Overrides::default();
        read_params_file(&f, &mut o).unwrap();
        let names: Vec<_> = o
            .for_node("/arm1/anticipator")
            .into_iter()
            .map(|(o, _)| o.name.clone())
            .collect();
        assert_eq!(names, ["steps", "qos.depth"]);
        // Malformed files name the problem.
        for (text, says) in [
            ("sight_node:\n  steps: 3\n", "value before ros__parameters"),
            ("ros__parameters:\n  steps: 3\n", "no node names"),
            ("bad-node:\n  ros__parameters:\n    steps: 3\n", "bad-node"),
            ("- 1\n", "map of node names"),
        ] {
            std::fs::write(&f, text).unwrap();
            let e = format!(
                "{:#}",
                read_params_file(&f, &mut Overrides::default()).unwrap_err()
            );
            assert!(e.contains(says), "{text}: {e}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn arguments_parse_or_name_what_is_wrong() {
        let a = RosArgs::parse(&words(&[
            "-r",
            "__ns:=/arm1",
            "--log-level",
            "debug",
            "--log-level",
            "arm1.anticipator:=warn",
            "--disable-stdout-logs",
            "--",
            "--ros-args",
            "-e",
            "/arm1/anticipator",
        ]))
        .unwrap();
        assert_eq!(a.rules.len(), 1);
        assert_eq!(
            a.log_levels.level_of("arm1.anticipator"),
            Some(LogLevel::Warn)
        );
        assert_eq!(
            a.log_levels.level_of("arm1.anticipator.child"),
            Some(LogLevel::Warn)
        );
        assert_eq!(a.log_levels.level_of("sight_node"), Some(LogLevel::Debug));
        assert!(!a.stdout_logs);
        assert_eq!(a.enclave.as_deref(), Some("/arm1/anticipator"));
        let err = |w: &[&str]| format!("{:#}", RosArgs::parse(&words(w)).unwrap_err());
        assert!(err(&["-r"]).contains("trailing -r"));
        assert!(err(&["-r", "__ns:=arm1"]).contains("__ns:=arm1"));
        assert!(err(&["--log-level", "loud"]).contains("'loud'"));
        assert!(err(&["-p", "steps"]).contains("NAME:=VALUE"));
        assert!(err(&["-p", "a*:=1"]).contains("'a*'"));
        assert!(err(&["--frobnicate"]).contains("'--frobnicate'"));
        assert!(err(&["--", "extra"]).contains("'extra'"));
        assert!(err(&["--log-config-file", "x"]).contains("not supported"));
        assert!(err(&["--params-file", "/nonexistent/p.yaml"]).contains("/nonexistent/p.yaml"));
    }
}
