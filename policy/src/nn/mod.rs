//! Building blocks the towers and heads share: linear layers, RMSNorm and the attention
//! kernel ([`layers`]), fused CPU kernels for GELU, softmax and attention ([`fastmath`]), and
//! big_vision's attention masks and RoPE positions ([`masks`]). A foundation: it imports
//! nothing of the crate above it.

pub mod fastmath;
pub mod layers;
pub mod masks;
