//! Penetration guidance: the signed-distance grid fast path ([`sdf`]).

pub mod sdf;
