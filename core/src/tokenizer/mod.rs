//! The causal video tokenizer that turns future frames into the policy's
//! video tokens and its predicted tokens back into imagined frames: Cosmos
//! DV-style (Haar patching, factorised causal 3-D convolutions, FSQ
//! [8,8,8,5,5,5]) with configurable widths. Its tensor names match the
//! public DV4×8×8 checkpoint, which `core/scripts/convert_cosmos.py` turns
//! into a checkpoint directory this module loads.

pub mod checkpoint;
pub mod config;
pub mod fsq;
pub mod imagine;
pub mod layers;
pub mod metrics;
pub mod model;
pub mod norm;
pub mod patching;
pub mod train;

pub use checkpoint::load;
pub use config::TokenizerConfig;
pub use fsq::Fsq;
pub use model::VideoTokenizer;
