//! Penetration guidance: the loss and its sampler hook ([`penetration`]), the signed-distance
//! grid fast path ([`sdf`]) and autograd-free hand posing for finding penetrating vertices ([`fast`]).

pub mod fast;
pub mod penetration;
pub mod sdf;
