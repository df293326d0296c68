//! `sight security`: SROS2 keystores and enclaves for users without a ROS installation
//! (docs/security.md).

use super::node::ParamArgs;
use anyhow::Result;
use std::path::PathBuf;

/// `sight security ...`.
#[derive(clap::Subcommand, Debug)]
pub enum SecurityCommand {
    /// Make a keystore as `ros2 security create_keystore` does: a CA (identity and permissions)
    /// and a governance document (authentication required, everything encrypted) signed by it.
    CreateKeystore {
        /// The keystore directory (created; refused if it already holds a keystore).
        dir: PathBuf,
        /// Domain id the governance covers (default: ROS_DOMAIN_ID, else 0).
        #[arg(long)]
        domain_id: Option<u16>,
    },
    /// Make an enclave as `ros2 security create_enclave` does, with permissions for exactly the
    /// node's topics (after the remapping and topic parameters given here).
    CreateEnclave {
        /// The keystore directory.
        dir: PathBuf,
        /// The enclave, e.g. /sight_node (the node's default) or /peer.
        enclave: String,
        /// node: read the node's inputs, write its outputs; peer: the other side (camera stack,
        /// planner, tests).
        #[arg(long, value_enum, default_value = "node")]
        profile: ProfileArg,
        /// Domain id the permissions cover (default: the parameters' domain_id, i.e. ROS_DOMAIN_ID or -p domain_id:=).
        #[arg(long)]
        domain_id: Option<u16>,
        /// The node's parameters, for its topic names.
        #[command(flatten)]
        params: ParamArgs,
    },
}

/// `--profile` of `create-enclave`.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum ProfileArg {
    /// The node's side.
    Node,
    /// A peer's side.
    Peer,
}

/// Runs `sight security`.
pub fn run(c: &SecurityCommand) -> Result<()> {
    #[cfg(feature = "security")]
    {
        use crate::ros::keystore::{Profile, create_enclave, create_keystore};
        match c {
            SecurityCommand::CreateKeystore { dir, domain_id } => {
                let d = match domain_id {
                    Some(d) => *d,
                    None => crate::ros::params::resolve(None, &[])?.params.domain_id,
                };
                create_keystore(dir, d)?;
                println!(
                    "created keystore {} (governance for domain {d})",
                    dir.display()
                );
            }
            SecurityCommand::CreateEnclave {
                dir,
                enclave,
                profile,
                domain_id,
                params,
            } => {
                let r = params.resolve()?;
                let d = domain_id.unwrap_or(r.params.domain_id);
                let profile = match profile {
                    ProfileArg::Node => Profile::Node,
                    ProfileArg::Peer => Profile::Peer,
                };
                let out = create_enclave(dir, enclave, profile, &r, d)?;
                println!(
                    "created enclave {enclave} in {} (domain {d})",
                    out.display()
                );
            }
        }
        Ok(())
    }
    #[cfg(not(feature = "security"))]
    {
        let _ = c;
        anyhow::bail!(
            "this sight was built without the `security` feature (rebuild with `--features security`)"
        )
    }
}
