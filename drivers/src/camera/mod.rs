//! Cameras: a test pattern that moves and carries its frame number, so a
//! viewer (or a test) can see that frames flow, in order, without loss; and
//! any FFmpeg input (a file, a stream, a capture device) through PyAV; and
//! what the machine's V4L2 devices offer; a V4L2 webcam read natively, and
//! its frames into RGB; an Intel RealSense (colour and aligned depth).

pub mod convert;
mod font;
pub mod realsense;
pub mod test_pattern;
pub mod v4l2;
pub mod v4l2_capture;
pub mod video;

pub use realsense::{RealsenseCamera, RealsenseRead, RealsenseRequest};
pub use test_pattern::TestPattern;
pub use v4l2_capture::{RawFrame, V4l2Capture, V4l2PixelFormat, V4l2Request};
pub use video::{CameraError, VideoFrame, VideoInput, VideoSource};
