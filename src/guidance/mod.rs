//! Penetration guidance: the loss and its sampler hook ([`penetration`]) and the signed-distance
//! grid fast path ([`sdf`]).

pub mod penetration;
pub mod sdf;
