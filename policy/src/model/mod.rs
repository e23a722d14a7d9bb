//! pi0 in candle: the SigLIP vision tower ([`siglip`]), the joint two-expert Gemma
//! ([`gemma`]), and their assembly with the flow-matching sampler and loss ([`pi0`]), with
//! GeoPredict's blocks when the config has them. Imports `config`, `nn` and `geopredict`.

pub mod gemma;
pub mod pi0;
pub mod siglip;
