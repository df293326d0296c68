//! SROS2 on the node: the `ROS_SECURITY_*` variables as rcl reads them, the enclave directory of
//! a keystore (`ros2 security create_keystore` / `sight security create-keystore` layout), and
//! the DDS Security configuration rustdds's builtin plugins take from it. Fails closed: Enforce
//! with anything missing, or a build without the `security` feature, refuses to start.

use anyhow::{Result, bail};
use std::path::{Path, PathBuf};

/// The files rcl looks for in an enclave directory (rmw_dds_common/security.cpp), in its order.
pub const ENCLAVE_FILES: [&str; 6] = [
    "identity_ca.cert.pem",
    "cert.pem",
    "key.pem",
    "permissions_ca.cert.pem",
    "governance.p7s",
    "permissions.p7s",
];

/// `ROS_SECURITY_STRATEGY`: what to do when security is enabled but cannot be set up.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Strategy {
    /// Refuse to start (`ROS_SECURITY_STRATEGY=Enforce`).
    Enforce,
    /// Fall back to plain DDS with a warning (any other value, as in rcl).
    Permissive,
}

/// The security settings of the environment (the default: security disabled).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SecurityEnv {
    /// `ROS_SECURITY_ENABLE=true` (exactly, as rcl compares it).
    pub enable: bool,
    /// `ROS_SECURITY_STRATEGY`.
    pub strategy: Strategy,
    /// `ROS_SECURITY_KEYSTORE`.
    pub keystore: Option<PathBuf>,
    /// `ROS_SECURITY_ENCLAVE_OVERRIDE`.
    pub enclave_override: Option<String>,
}

impl Default for SecurityEnv {
    fn default() -> Self {
        SecurityEnv::read(&|_| None)
    }
}

impl SecurityEnv {
    /// Reads the variables through `var` (the process environment: `|n| std::env::var(n).ok()`).
    pub fn read(var: &dyn Fn(&str) -> Option<String>) -> SecurityEnv {
        let get = |name: &str| var(name).filter(|v| !v.is_empty());
        SecurityEnv {
            enable: get("ROS_SECURITY_ENABLE").as_deref() == Some("true"),
            strategy: match get("ROS_SECURITY_STRATEGY").as_deref() {
                Some("Enforce") => Strategy::Enforce,
                _ => Strategy::Permissive,
            },
            keystore: get("ROS_SECURITY_KEYSTORE").map(PathBuf::from),
            enclave_override: get("ROS_SECURITY_ENCLAVE_OVERRIDE"),
        }
    }
}

/// How the node joins DDS.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Plan {
    /// Plain DDS (security disabled, or Permissive without a usable enclave).
    Plain,
    /// DDS Security with the files of this enclave directory.
    Secure {
        /// The enclave's name, e.g. `/sight_node`.
        enclave: String,
        /// `KEYSTORE/enclaves/<enclave>`.
        dir: PathBuf,
    },
}

/// Checks an enclave name: absolute, `/`-separated ROS names (letters, digits, `_`), no `..`.
pub fn check_enclave_name(name: &str) -> Result<()> {
    let Some(rest) = name.strip_prefix('/') else {
        bail!("enclave '{name}' is not absolute (it must start with '/', e.g. /sight_node)");
    };
    if rest.is_empty() {
        return Ok(()); // "/": the keystore's enclaves/ directory itself, as rcl allows
    }
    for part in rest.split('/') {
        let ok = !part.is_empty()
            && part.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
            && !part.starts_with(|c: char| c.is_ascii_digit());
        if !ok {
            bail!(
                "enclave '{name}': '{part}' is not a ROS name token (letters, digits and '_', not starting with a digit)"
            );
        }
    }
    Ok(())
}

/// The directory of `enclave` in `keystore`.
pub fn enclave_dir(keystore: &Path, enclave: &str) -> PathBuf {
    keystore
        .join("enclaves")
        .join(enclave.trim_start_matches('/'))
}

/// What is missing for `enclave` in `keystore`, or None when every file of the enclave is there.
fn missing(keystore: &Path, enclave: &str) -> Option<String> {
    if !keystore.is_dir() {
        return Some(format!(
            "the keystore {} (ROS_SECURITY_KEYSTORE) is not a directory",
            keystore.display()
        ));
    }
    let dir = enclave_dir(keystore, enclave);
    if !dir.is_dir() {
        return Some(format!(
            "the keystore {} has no enclave {enclave} (no directory {}; make it with `sight security create-enclave {} {enclave}` or `ros2 security create_enclave`)",
            keystore.display(),
            dir.display(),
            keystore.display()
        ));
    }
    let absent: Vec<&str> = ENCLAVE_FILES
        .iter()
        .copied()
        .filter(|f| !dir.join(f).is_file())
        .collect();
    (!absent.is_empty()).then(|| {
        format!(
            "the enclave {} lacks {} (or they are dangling links)",
            dir.display(),
            absent.join(", ")
        )
    })
}

/// Decides how the node `node_fqn` (e.g. `/sight_node`) joins DDS, given the environment and an
/// `--enclave` ROS argument. Errors (Enforce) name what is missing; Permissive falls back with a
/// warning. `compiled` says whether this build has the DDS Security plugins.
pub fn plan(
    env: &SecurityEnv,
    cli_enclave: Option<&str>,
    node_fqn: &str,
    compiled: bool,
) -> Result<Plan> {
    if !env.enable {
        return Ok(Plan::Plain);
    }
    // rcl: ROS_SECURITY_ENCLAVE_OVERRIDE wins over --enclave; without either the node's name.
    let enclave = env
        .enclave_override
        .as_deref()
        .or(cli_enclave)
        .unwrap_or(node_fqn)
        .to_string();
    let problem = if !compiled {
        Some(
            "this sight was built without the `security` feature (rebuild with `--features security`)"
                .to_string(),
        )
    } else if let Err(e) = check_enclave_name(&enclave) {
        Some(format!("{e:#}"))
    } else {
        match &env.keystore {
            None => Some("ROS_SECURITY_KEYSTORE is not set".to_string()),
            Some(k) => missing(k, &enclave),
        }
    };
    match (problem, env.strategy) {
        (None, _) => Ok(Plan::Secure {
            dir: enclave_dir(env.keystore.as_deref().expect("checked"), &enclave),
            enclave,
        }),
        (Some(p), Strategy::Enforce) => bail!(
            "ROS_SECURITY_ENABLE=true with ROS_SECURITY_STRATEGY=Enforce, but {p}: refusing to start without DDS Security"
        ),
        (Some(p), Strategy::Permissive) => {
            tracing::warn!(
                "ROS_SECURITY_ENABLE=true but {p}; ROS_SECURITY_STRATEGY is not Enforce, so the node runs on plain, unauthenticated DDS"
            );
            Ok(Plan::Plain)
        }
    }
}

/// The DDS Security configuration of an enclave directory (rcl's file names; unencrypted key).
#[cfg(feature = "security")]
pub fn config_files(dir: &Path) -> rustdds::DomainParticipantSecurityConfigFiles {
    rustdds::DomainParticipantSecurityConfigFiles::with_ros_default_names(dir, String::new())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(vars: &[(&str, &str)]) -> SecurityEnv {
        let vars: Vec<(String, String)> = vars
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        SecurityEnv::read(&move |n| vars.iter().find(|(k, _)| k == n).map(|(_, v)| v.clone()))
    }

    #[test]
    fn disabled_unless_exactly_true() {
        for v in ["", "false", "1", "TRUE"] {
            let e = env(&[
                ("ROS_SECURITY_ENABLE", v),
                ("ROS_SECURITY_STRATEGY", "Enforce"),
            ]);
            assert_eq!(plan(&e, None, "/sight_node", true).unwrap(), Plan::Plain);
        }
    }

    #[test]
    fn enforce_refuses_what_is_missing_and_permissive_falls_back() {
        let dir = std::env::temp_dir().join(format!("sight-sec-unit-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let ks = dir.to_str().unwrap();
        let on = |strategy: &str, extra: &[(&str, &str)]| {
            let mut v = vec![
                ("ROS_SECURITY_ENABLE", "true"),
                ("ROS_SECURITY_STRATEGY", strategy),
            ];
            v.extend_from_slice(extra);
            env(&v)
        };
        let err = |e: &SecurityEnv, compiled| {
            format!("{:#}", plan(e, None, "/sight_node", compiled).unwrap_err())
        };
        assert!(err(&on("Enforce", &[]), true).contains("ROS_SECURITY_KEYSTORE is not set"));
        let e = on("Enforce", &[("ROS_SECURITY_KEYSTORE", ks)]);
        assert!(
            err(&e, true).contains("is not a directory"),
            "{}",
            err(&e, true)
        );
        std::fs::create_dir_all(dir.join("enclaves/sight_node")).unwrap();
        std::fs::write(dir.join("enclaves/sight_node/cert.pem"), "x").unwrap();
        let m = err(&e, true);
        assert!(m.contains("lacks identity_ca.cert.pem, key.pem"), "{m}");
        let o = on(
            "Enforce",
            &[
                ("ROS_SECURITY_KEYSTORE", ks),
                ("ROS_SECURITY_ENCLAVE_OVERRIDE", "/robot/arm"),
            ],
        );
        assert!(err(&o, true).contains("no enclave /robot/arm"));
        assert!(err(&on("Enforce", &[]), false).contains("without the `security` feature"));
        let bad = on(
            "Enforce",
            &[
                ("ROS_SECURITY_KEYSTORE", ks),
                ("ROS_SECURITY_ENCLAVE_OVERRIDE", "/../etc"),
            ],
        );
        assert!(err(&bad, true).contains("not a ROS name token"));
        for s in ["Permissive", "", "enforce"] {
            let p = on(s, &[("ROS_SECURITY_KEYSTORE", ks)]);
            assert_eq!(plan(&p, None, "/sight_node", true).unwrap(), Plan::Plain);
            assert_eq!(plan(&p, None, "/sight_node", false).unwrap(), Plan::Plain);
        }
        for f in ENCLAVE_FILES {
            std::fs::write(dir.join("enclaves/sight_node").join(f), "x").unwrap();
        }
        // --enclave names another enclave than the node's; the override would win over it.
        let m = format!(
            "{:#}",
            plan(&e, Some("/other"), "/sight_node", true).unwrap_err()
        );
        assert!(m.contains("no enclave /other"), "{m}");
        assert_eq!(
            plan(&e, None, "/sight_node", true).unwrap(),
            Plan::Secure {
                enclave: "/sight_node".into(),
                dir: dir.join("enclaves/sight_node")
            }
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
