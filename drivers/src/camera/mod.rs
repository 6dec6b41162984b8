//! Cameras. For now: a test pattern that moves and carries its frame number,
//! so a viewer (or a test) can see that frames flow, in order, without loss.

mod font;
pub mod test_pattern;

pub use test_pattern::TestPattern;
