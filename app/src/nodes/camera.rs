//! The camera node: one frame per period, written straight into a loaned
//! shared-memory slice (no copy on the way to any subscriber).

use foresight_core::bus::{topic, Bus};
use foresight_core::clock::{now_ns, Ticker};
use foresight_core::msg::{FrameHeader, PixelFormat};
use foresight_core::setup::{CameraDriver, CameraSpec};
use foresight_drivers::camera::TestPattern;

use crate::signals;

pub fn run(bus: &Bus, spec: &CameraSpec) -> anyhow::Result<()> {
    let name = spec.name.get_ref();
    let pattern = match spec.driver {
        CameraDriver::TestPattern => TestPattern::new(spec.width, spec.height),
    };
    let mut out = bus.slice_publisher::<FrameHeader>(&topic::camera_frame(name), pattern.len())?;
    let mut ticker = Ticker::new(spec.fps);
    tracing::info!("camera `{name}` up: {}×{} at {} fps", spec.width, spec.height, spec.fps);
    let mut index = 0u64;
    while !signals::stop_requested() {
        ticker.wait();
        let mut header = FrameHeader::new(spec.width, spec.height, PixelFormat::Rgb8);
        header.header.timestamp_ns = now_ns();
        out.publish_with(header, pattern.len(), |buf| pattern.render(index, buf))?;
        index += 1;
    }
    Ok(())
}
