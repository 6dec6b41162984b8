//! Cameras: a test pattern that moves and carries its frame number, so a
//! viewer (or a test) can see that frames flow, in order, without loss; and
//! any FFmpeg input (a file, a stream, a capture device) through PyAV; and
//! what the machine's V4L2 devices offer, and their frames into RGB.

pub mod convert;
mod font;
pub mod test_pattern;
pub mod v4l2;
pub mod video;

pub use test_pattern::TestPattern;
pub use video::{CameraError, VideoFrame, VideoInput, VideoSource};
