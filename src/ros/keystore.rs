//! SROS2 keystores without a ROS installation: the layout, certificates, governance and
//! permissions `ros2 security create_keystore` / `create_enclave` make (sros2 0.13), signed with
//! OpenSSL (the `openssl` crate: X.509 builder, PKCS#7 S/MIME), so either tool's keystore works
//! with the other and with every DDS vendor's builtin plugins.
//!
//! ```text
//! KEYSTORE/public/{ca.cert.pem, identity_ca.cert.pem -> ca.cert.pem, permissions_ca.cert.pem -> ca.cert.pem}
//! KEYSTORE/private/{ca.key.pem, identity_ca.key.pem -> ca.key.pem, permissions_ca.key.pem -> ca.key.pem}
//! KEYSTORE/enclaves/{governance.xml, governance.p7s}
//! KEYSTORE/enclaves/<enclave>/{cert.pem, key.pem, identity_ca.cert.pem, permissions_ca.cert.pem,
//!                              governance.p7s (links), permissions.xml, permissions.p7s}
//! ```

use super::params::Resolved;
use super::security::{check_enclave_name, enclave_dir};
use crate::util::write_atomic;
use anyhow::{Context, Result, anyhow, bail};
use openssl::asn1::{Asn1Integer, Asn1Time};
use openssl::bn::{BigNum, MsbOption};
use openssl::ec::{EcGroup, EcKey};
use openssl::hash::MessageDigest;
use openssl::nid::Nid;
use openssl::pkcs7::{Pkcs7, Pkcs7Flags};
use openssl::pkey::{PKey, Private};
use openssl::stack::Stack;
use openssl::x509::extension::BasicConstraints;
use openssl::x509::{X509, X509NameBuilder};
use std::path::{Path, PathBuf};

/// The common name of the keystore's CA (sros2's default).
pub const CA_COMMON_NAME: &str = "sros2CA";

/// What `create-enclave` grants: the node's own topics, or the other side of them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Profile {
    /// `sight node`: subscribe to its inputs, publish its outputs.
    Node,
    /// A peer of the node (camera stack, planner): publish the node's inputs, read its outputs.
    Peer,
}

/// The DDS topics (`rt/...`) of the node after remapping: (what it reads, what it writes).
pub fn node_topics(r: &Resolved) -> (Vec<String>, Vec<String>) {
    let p = &r.params;
    let dds = |t: &str| {
        let t = r.topic(t);
        format!("rt{}{t}", if t.starts_with('/') { "" } else { "/" })
    };
    // The one image topic image_transport's choice subscribes (already resolved).
    let image = super::transport::image_source(r).topic().to_string();
    let inputs = [
        &image,
        &p.task_topic,
        &p.detections_topic,
        &p.wrist_pose_topic,
        &p.camera_info_topic,
    ];
    let outputs = [
        &p.trajectories_topic,
        &p.markers_topic,
        &p.diagnostics_topic,
    ];
    let mut reads: Vec<String> = inputs
        .iter()
        .filter(|t| !t.is_empty())
        .map(|t| dds(t))
        .collect();
    let mut writes: Vec<String> = outputs.iter().map(|t| dds(t)).collect();
    // TF (read both, broadcast on /tf) and the planner's standard messages.
    reads.extend([dds("/tf"), dds("/tf_static")]);
    writes.push(dds("/tf"));
    if !p.joint_trajectory_topic.is_empty() {
        writes.push(dds(&p.joint_trajectory_topic));
    }
    if !p.paths_topic.is_empty() {
        for body in super::planner::BODIES {
            writes.push(dds(&super::planner::path_topic(&p.paths_topic, body)));
        }
    }
    if p.use_sim_time {
        reads.push(dds(super::clock::CLOCK_TOPIC));
    }
    // ros2-client's own: every context creates the rosout and parameter-events topics (the node
    // writes both) and shares the graph; its Spinner serves the parameter services (and reads
    // /clock under use_sim_time, granted above).
    writes.extend(["rt/parameter_events".into(), "rt/rosout".into()]);
    let (name, ns) = super::node::identity(r);
    let fqn = match ns.as_str() {
        "/" => format!("/{name}"),
        ns => format!("{ns}/{name}"),
    };
    let (requests, replies) = super::node_params::service_topics(&fqn);
    reads.extend(requests);
    writes.extend(replies);
    for v in [&mut reads, &mut writes] {
        v.push("ros_discovery_info".into());
        v.sort();
        v.dedup();
    }
    (reads, writes)
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// The governance document sros2 writes: authenticated participants only, discovery and
/// liveliness encrypted, every topic access-controlled with its data and metadata encrypted,
/// RTPS messages signed.
pub fn governance_xml(domain_id: u16) -> String {
    format!(
        r#"<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-SECURITY/20170901/omg_shared_ca_governance.xsd">
  <domain_access_rules>
    <domain_rule>
      <domains>
        <id>{domain_id}</id>
      </domains>
      <allow_unauthenticated_participants>false</allow_unauthenticated_participants>
      <enable_join_access_control>true</enable_join_access_control>
      <discovery_protection_kind>ENCRYPT</discovery_protection_kind>
      <liveliness_protection_kind>ENCRYPT</liveliness_protection_kind>
      <rtps_protection_kind>SIGN</rtps_protection_kind>
      <topic_access_rules>
        <topic_rule>
          <topic_expression>*</topic_expression>
          <enable_discovery_protection>true</enable_discovery_protection>
          <enable_liveliness_protection>true</enable_liveliness_protection>
          <enable_read_access_control>true</enable_read_access_control>
          <enable_write_access_control>true</enable_write_access_control>
          <metadata_protection_kind>ENCRYPT</metadata_protection_kind>
          <data_protection_kind>ENCRYPT</data_protection_kind>
        </topic_rule>
      </topic_access_rules>
    </domain_rule>
  </domain_access_rules>
</dds>
"#
    )
}

/// A permissions document in sros2's form: one grant for `CN=<enclave>`, valid as long as its
/// certificate, allowing exactly `publish` and `subscribe` on `domain_id`, denying the rest.
pub fn permissions_xml(
    enclave: &str,
    domain_id: u16,
    not_before: &str,
    not_after: &str,
    publish: &[String],
    subscribe: &[String],
) -> String {
    let list = |v: &[String]| {
        v.iter()
            .map(|t| format!("            <topic>{}</topic>\n", xml_escape(t)))
            .collect::<String>()
    };
    let e = xml_escape(enclave);
    format!(
        r#"<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-SECURITY/20170901/omg_shared_ca_permissions.xsd">
  <permissions>
    <grant name="{e}">
      <subject_name>CN={e}</subject_name>
      <validity>
        <not_before>{not_before}</not_before>
        <not_after>{not_after}</not_after>
      </validity>
      <allow_rule>
        <domains>
          <id>{domain_id}</id>
        </domains>
        <publish>
          <topics>
{}          </topics>
        </publish>
        <subscribe>
          <topics>
{}          </topics>
        </subscribe>
      </allow_rule>
      <default>DENY</default>
    </grant>
  </permissions>
</dds>
"#,
        list(publish),
        list(subscribe)
    )
}

fn public(ks: &Path, f: &str) -> PathBuf {
    ks.join("public").join(f)
}

fn private(ks: &Path, f: &str) -> PathBuf {
    ks.join("private").join(f)
}

/// Whether `ks` holds what sros2's `is_valid_keystore` asks for.
pub fn is_keystore(ks: &Path) -> bool {
    public(ks, "permissions_ca.cert.pem").is_file()
        && public(ks, "identity_ca.cert.pem").is_file()
        && private(ks, "permissions_ca.key.pem").is_file()
        && private(ks, "identity_ca.key.pem").is_file()
        && ks.join("enclaves/governance.p7s").is_file()
}

/// A new P-256 key (DDS Security 9.3.1: prime256v1).
fn new_key() -> Result<PKey<Private>> {
    let group = EcGroup::from_curve_name(Nid::X9_62_PRIME256V1)?;
    Ok(PKey::from_ec_key(EcKey::generate(&group)?)?)
}

/// A certificate for `subject` (CN), signed by `issuer` (None: self-signed CA), valid from a day
/// ago (as sros2, for peers with skewed clocks) for 3650 days, SHA-256.
fn new_cert(
    subject: &str,
    key: &PKey<Private>,
    issuer: Option<(&X509, &PKey<Private>)>,
) -> Result<X509> {
    let mut name = X509NameBuilder::new()?;
    name.append_entry_by_nid(Nid::COMMONNAME, subject)?;
    let name = name.build();
    let mut b = X509::builder()?;
    b.set_version(2)?;
    let mut serial = BigNum::new()?;
    serial.rand(159, MsbOption::MAYBE_ZERO, false)?;
    let serial = Asn1Integer::from_bn(&serial)?;
    b.set_serial_number(&serial)?;
    b.set_subject_name(&name)?;
    b.set_pubkey(key)?;
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)?
        .as_secs() as i64;
    let (from, until) = (
        Asn1Time::from_unix(now - 86_400)?,
        Asn1Time::from_unix(now + 3650 * 86_400)?,
    );
    b.set_not_before(&from)?;
    b.set_not_after(&until)?;
    match issuer {
        None => {
            b.set_issuer_name(&name)?;
            b.append_extension(BasicConstraints::new().critical().ca().pathlen(1).build()?)?;
            b.sign(key, MessageDigest::sha256())?;
        }
        Some((ca, ca_key)) => {
            b.set_issuer_name(ca.subject_name())?;
            b.append_extension(BasicConstraints::new().build()?)?;
            b.sign(ca_key, MessageDigest::sha256())?;
        }
    }
    Ok(b.build())
}

/// Signs `content` as S/MIME (detached, text), as sros2's `create_smime_signed_file` does.
pub fn smime_sign(cert: &X509, key: &PKey<Private>, content: &[u8]) -> Result<Vec<u8>> {
    let flags = Pkcs7Flags::DETACHED | Pkcs7Flags::TEXT;
    let no_extra_certs: Stack<X509> = Stack::new()?;
    let p7 = Pkcs7::sign(cert, key, &no_extra_certs, content, flags)?;
    Ok(p7.to_smime(content, flags)?)
}

fn read_cert(path: &Path) -> Result<X509> {
    let pem = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    X509::from_pem(&pem).map_err(|e| anyhow!("{} is not a PEM certificate: {e}", path.display()))
}

fn read_key(path: &Path) -> Result<PKey<Private>> {
    let pem = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    PKey::private_key_from_pem(&pem).map_err(|e| {
        anyhow!(
            "{} is not an unencrypted PEM private key: {e}",
            path.display()
        )
    })
}

/// Writes a private key, readable by its owner only.
fn write_key(path: &Path, key: &PKey<Private>) -> Result<()> {
    write_atomic(path, &key.private_key_to_pem_pkcs8()?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))?;
    Ok(())
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

/// A relative symbolic link `dst -> src` (replacing an older one), as sros2 makes them.
fn link(src: &Path, dst: &Path) -> Result<()> {
    if dst.symlink_metadata().is_ok() {
        std::fs::remove_file(dst).with_context(|| format!("cannot replace {}", dst.display()))?;
    }
    std::os::unix::fs::symlink(src, dst)
        .with_context(|| format!("cannot link {} to {}", dst.display(), src.display()))
}

/// `sight security create-keystore`: a CA (identity and permissions), and the governance for
/// `domain_id` signed by it. Refuses a directory that already holds a keystore.
pub fn create_keystore(ks: &Path, domain_id: u16) -> Result<()> {
    if is_keystore(ks) {
        bail!("{} already holds a keystore", ks.display());
    }
    for d in ["public", "private", "enclaves"] {
        std::fs::create_dir_all(ks.join(d))
            .with_context(|| format!("cannot create {}", ks.join(d).display()))?;
    }
    let key = new_key()?;
    let ca = new_cert(CA_COMMON_NAME, &key, None)?;
    write_key(&private(ks, "ca.key.pem"), &key)?;
    write(&public(ks, "ca.cert.pem"), &ca.to_pem()?)?;
    for which in ["identity_ca", "permissions_ca"] {
        link(
            Path::new("ca.cert.pem"),
            &public(ks, &format!("{which}.cert.pem")),
        )?;
        link(
            Path::new("ca.key.pem"),
            &private(ks, &format!("{which}.key.pem")),
        )?;
    }
    let gov = governance_xml(domain_id);
    write(&ks.join("enclaves/governance.xml"), gov.as_bytes())?;
    write(
        &ks.join("enclaves/governance.p7s"),
        &smime_sign(&ca, &key, gov.as_bytes())?,
    )?;
    Ok(())
}

/// An XML dateTime (UTC) of an ASN.1 time, e.g. `2026-12-15T10:00:00`.
fn xml_time(t: &openssl::asn1::Asn1TimeRef) -> Result<String> {
    let epoch = Asn1Time::from_unix(0)?;
    let d = epoch.diff(t)?;
    let secs = d.days as i64 * 86_400 + d.secs as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    Ok(format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    ))
}

/// `sight security create-enclave`: an identity (key and certificate from the keystore's
/// identity CA) for `enclave`, links to the CA certificates and governance, and permissions for
/// `profile` over the node's topics in `r` (after remapping) on `domain_id`, signed by the
/// permissions CA. Returns the enclave directory.
pub fn create_enclave(
    ks: &Path,
    enclave: &str,
    profile: Profile,
    r: &Resolved,
    domain_id: u16,
) -> Result<PathBuf> {
    check_enclave_name(enclave)?;
    if enclave == "/" {
        bail!(
            "enclave '/' is the keystore's enclaves directory itself: name one, e.g. /sight_node"
        );
    }
    if !is_keystore(ks) {
        bail!(
            "{} is not a keystore (make one with `sight security create-keystore {}`)",
            ks.display(),
            ks.display()
        );
    }
    let dir = enclave_dir(ks, enclave);
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let rel = |target: &Path| -> PathBuf {
        // From KEYSTORE/enclaves/<a>/<b> up to KEYSTORE: one ".." per component below it.
        let depth = dir
            .strip_prefix(ks)
            .map(|p| p.components().count())
            .unwrap_or(0);
        let mut p = PathBuf::new();
        for _ in 0..depth {
            p.push("..");
        }
        p.join(target)
    };
    for f in ["identity_ca.cert.pem", "permissions_ca.cert.pem"] {
        link(&rel(&Path::new("public").join(f)), &dir.join(f))?;
    }
    link(
        &rel(Path::new("enclaves/governance.p7s")),
        &dir.join("governance.p7s"),
    )?;
    let (cert_path, key_path) = (dir.join("cert.pem"), dir.join("key.pem"));
    if !cert_path.is_file() || !key_path.is_file() {
        let ca = read_cert(&public(ks, "identity_ca.cert.pem"))?;
        let ca_key = read_key(&private(ks, "identity_ca.key.pem"))?;
        let key = new_key()?;
        let cert = new_cert(enclave, &key, Some((&ca, &ca_key)))?;
        write_key(&key_path, &key)?;
        write(&cert_path, &cert.to_pem()?)?;
    }
    let cert = read_cert(&cert_path)?;
    let (reads, writes) = node_topics(r);
    let (publish, subscribe) = match profile {
        Profile::Node => (writes, reads),
        Profile::Peer => (reads, writes),
    };
    let xml = permissions_xml(
        enclave,
        domain_id,
        &xml_time(cert.not_before())?,
        &xml_time(cert.not_after())?,
        &publish,
        &subscribe,
    );
    write(&dir.join("permissions.xml"), xml.as_bytes())?;
    let pca = read_cert(&public(ks, "permissions_ca.cert.pem"))?;
    let pca_key = read_key(&private(ks, "permissions_ca.key.pem"))?;
    write(
        &dir.join("permissions.p7s"),
        &smime_sign(&pca, &pca_key, xml.as_bytes())?,
    )?;
    Ok(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn xml_time_is_the_certificates_utc_time() {
        let t = Asn1Time::from_unix(1_781_431_200).unwrap(); // 2026-06-14T10:00:00Z
        assert_eq!(xml_time(&t).unwrap(), "2026-06-14T10:00:00");
        let t = Asn1Time::from_unix(951_782_400).unwrap(); // 2000-02-29T00:00:00Z
        assert_eq!(xml_time(&t).unwrap(), "2000-02-29T00:00:00");
    }

    #[test]
    fn node_topics_follow_remapping_and_empty_topics_are_left_out() {
        let mut r = Resolved::default();
        r.params.detections_topic = String::new();
        r.names = crate::ros::names::Names::new(
            "sight_node",
            "/",
            vec![crate::ros::names::RemapRule::parse("/sight/task:=/robot/task").unwrap()],
        )
        .unwrap();
        let (reads, writes) = node_topics(&r);
        assert!(reads.contains(&"rt/robot/task".to_string()), "{reads:?}");
        assert!(
            !reads
                .iter()
                .any(|t| t.contains("sight/task") || t.contains("hand_detections"))
        );
        assert!(writes.contains(&"rt/sight/trajectories".to_string()));
        for t in [
            "rt/tf",
            "rt/sight/joint_trajectory",
            "rt/sight/paths/right_wrist",
        ] {
            assert!(writes.contains(&t.to_string()), "{t}: {writes:?}");
        }
        assert!(reads.contains(&"rt/tf_static".to_string()), "{reads:?}");
        assert!(writes.contains(&"ros_discovery_info".to_string()));
        // The parameter services: requests read, replies written.
        assert!(reads.contains(&"rq/sight_node/set_parametersRequest".to_string()));
        assert!(writes.contains(&"rr/sight_node/set_parametersReply".to_string()));
        assert!(writes.contains(&"rt/rosout".to_string()));
    }
}
