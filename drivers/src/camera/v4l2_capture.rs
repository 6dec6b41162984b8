//! `driver = "v4l2"`: a UVC webcam read through the kernel's V4L2 streaming
//! interface, with no FFmpeg in between. `linuxvideo` negotiates the mode
//! and sets the controls; the streaming itself (mmap buffers, queue and
//! dequeue) is done here, because `linuxvideo`'s stream hands out a buffer's
//! bytes but not its timestamp or sequence number, and the driver's
//! timestamp (taken when the frame was captured, on the monotonic clock the
//! run uses) is the point of a native camera.

use std::collections::BTreeMap;
use std::io;
use std::os::fd::AsRawFd;
use std::path::PathBuf;
use std::time::Duration;

use linuxvideo::format::{PixFormat, PixelFormat};
use linuxvideo::Fract;

use super::convert::{mjpeg_to_rgb, yuyv_to_rgb, ConvertError};
use super::v4l2::{probe, WantedMode};
use super::CameraError;

/// What a setup asks of a V4L2 camera.
#[derive(Debug, Clone, PartialEq)]
pub struct V4l2Request {
    pub device: PathBuf,
    pub format: V4l2PixelFormat,
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    /// Control values by `v4l2-ctl`'s names (`auto_exposure`, `focus_absolute`, …).
    pub controls: BTreeMap<String, i64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum V4l2PixelFormat {
    Mjpeg,
    Yuyv,
}

impl V4l2PixelFormat {
    fn fourcc(self) -> PixelFormat {
        match self {
            V4l2PixelFormat::Mjpeg => PixelFormat::MJPG,
            V4l2PixelFormat::Yuyv => PixelFormat::YUYV,
        }
    }

    fn ffmpeg_name(self) -> &'static str {
        match self {
            V4l2PixelFormat::Mjpeg => "mjpeg",
            V4l2PixelFormat::Yuyv => "yuyv422",
        }
    }
}

/// One dequeued frame, valid until the callback returns.
pub struct RawFrame<'a> {
    /// The used bytes of the buffer: one MJPEG frame, or packed YUYV rows.
    pub data: &'a [u8],
    /// When the driver captured it, on the monotonic clock (ns); None when
    /// the driver's timestamps are not monotonic.
    pub timestamp_ns: Option<u64>,
    /// The driver's frame counter: a gap is a frame the driver dropped.
    pub sequence: u32,
    /// The driver marked the buffer as corrupted.
    pub corrupted: bool,
    format: V4l2PixelFormat,
    width: usize,
    height: usize,
    stride: usize,
}

impl RawFrame<'_> {
    /// The frame as packed RGB into `rgb` (the loaned slice).
    pub fn to_rgb(&self, rgb: &mut [u8]) -> Result<(), ConvertError> {
        match self.format {
            V4l2PixelFormat::Mjpeg => mjpeg_to_rgb(self.data, self.width, self.height, rgb),
            V4l2PixelFormat::Yuyv => yuyv_to_rgb(self.data, self.width, self.height, self.stride, rgb),
        }
    }
}

/// An open, streaming V4L2 capture device.
pub struct V4l2Capture {
    camera: String,
    path: PathBuf,
    device: linuxvideo::VideoCaptureDevice,
    buffers: Vec<Mapped>,
    pub format: V4l2PixelFormat,
    pub width: u32,
    pub height: u32,
    /// Bytes per YUYV row (the driver may pad rows).
    pub stride: u32,
    /// The frame rate the device granted.
    pub fps: f64,
    /// The card's name, for the log.
    pub card: String,
}

struct Mapped {
    ptr: *mut libc::c_void,
    len: usize,
}

// SAFETY: the mappings belong to this capture alone and are only read
// between a dequeue and the next queue of the same buffer.
unsafe impl Send for V4l2Capture {}

const BUFFERS: u32 = 4;

impl V4l2Capture {
    /// Opens `req.device`, checks the mode against what it offers, sets the
    /// controls, negotiates, and starts streaming.
    pub fn open(camera: &str, req: &V4l2Request) -> Result<Self, CameraError> {
        let source = req.device.display().to_string();
        let err =
            |message: String| CameraError::Open { camera: camera.to_string(), source_name: source.clone(), message };
        let described = probe(&req.device).map_err(|e| err(open_hint(&e)))?;
        let Some(described) = described else {
            return Err(err("not a video capture device (`foresight camera list` shows the ones there are)".into()));
        };
        let want = WantedMode {
            format: Some(req.format.ffmpeg_name().into()),
            size: Some((req.width, req.height)),
            fps: Some(req.fps),
        };
        described.check(&want).map_err(err)?;
        let mut device = linuxvideo::Device::open(&req.device).map_err(|e| err(open_hint(&e)))?;
        set_controls(&mut device, &req.controls).map_err(err)?;
        let capture =
            device.video_capture(PixFormat::new(req.width, req.height, req.format.fourcc())).map_err(|e| {
                err(format!("setting {}×{} {}: {}", req.width, req.height, req.format.ffmpeg_name(), busy_hint(&e)))
            })?;
        let granted = capture.format();
        if (granted.width(), granted.height(), granted.pixel_format()) != (req.width, req.height, req.format.fourcc()) {
            return Err(err(format!(
                "asked for {}×{} {}, the device granted {}×{} {}",
                req.width,
                req.height,
                req.format.ffmpeg_name(),
                granted.width(),
                granted.height(),
                granted.pixel_format()
            )));
        }
        let stride = granted.bytes_per_line().max(req.width * 2);
        let interval = capture
            .set_frame_interval(Fract::new(1000, (req.fps * 1000.0).round() as u32))
            .map_err(|e| err(format!("setting {} fps: {e}", req.fps)))?;
        let fps = f64::from(interval.denominator()) / f64::from(interval.numerator().max(1));
        if (fps - req.fps).abs() > 0.01 * req.fps {
            return Err(err(format!("asked for {} fps, the device granted {fps:.2}", req.fps)));
        }
        let mut this = Self {
            camera: camera.to_string(),
            path: req.device.clone(),
            device: capture,
            buffers: Vec::new(),
            format: req.format,
            width: req.width,
            height: req.height,
            stride,
            fps,
            card: described.card,
        };
        this.start().map_err(|e| err(format!("starting the stream: {}", busy_hint(&e))))?;
        Ok(this)
    }

    fn start(&mut self) -> io::Result<()> {
        let fd = self.device.as_raw_fd();
        let mut req = raw::RequestBuffers {
            count: BUFFERS,
            type_: raw::BUF_TYPE_VIDEO_CAPTURE,
            memory: raw::MEMORY_MMAP,
            ..Default::default()
        };
        raw::ioctl(fd, raw::VIDIOC_REQBUFS, &mut req)?;
        if req.count == 0 {
            return Err(io::Error::other("the driver gave no buffers"));
        }
        for index in 0..req.count {
            let mut buf = raw::Buffer::new(index);
            raw::ioctl(fd, raw::VIDIOC_QUERYBUF, &mut buf)?;
            // SAFETY: the offset and length are the driver's for this buffer.
            let ptr = unsafe {
                libc::mmap(
                    std::ptr::null_mut(),
                    buf.length as usize,
                    libc::PROT_READ,
                    libc::MAP_SHARED,
                    fd,
                    buf.m.offset as libc::off_t,
                )
            };
            if ptr == libc::MAP_FAILED {
                return Err(io::Error::last_os_error());
            }
            self.buffers.push(Mapped { ptr, len: buf.length as usize });
            raw::ioctl(fd, raw::VIDIOC_QBUF, &mut buf)?;
        }
        raw::ioctl(fd, raw::VIDIOC_STREAMON, &mut { raw::BUF_TYPE_VIDEO_CAPTURE as libc::c_int })
    }

    /// Waits up to `timeout` for the next frame and hands it to `f`; None
    /// when none came. The buffer goes back to the driver after `f`.
    pub fn read_frame<T>(
        &mut self,
        timeout: Duration,
        f: impl FnOnce(RawFrame<'_>) -> T,
    ) -> Result<Option<T>, CameraError> {
        let fd = self.device.as_raw_fd();
        let read_err = |message: String| CameraError::Read {
            camera: self.camera.clone(),
            source_name: self.path.display().to_string(),
            message,
        };
        let mut poll = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
        // SAFETY: one valid pollfd.
        let n = unsafe { libc::poll(&mut poll, 1, timeout.as_millis().min(i32::MAX as u128) as i32) };
        if n < 0 {
            let e = io::Error::last_os_error();
            return if e.kind() == io::ErrorKind::Interrupted { Ok(None) } else { Err(read_err(e.to_string())) };
        }
        if n == 0 {
            return Ok(None);
        }
        if poll.revents & (libc::POLLERR | libc::POLLHUP) != 0 && poll.revents & libc::POLLIN == 0 {
            return Err(read_err("the device is gone (unplugged?)".into()));
        }
        let mut buf = raw::Buffer::new(0);
        raw::ioctl(fd, raw::VIDIOC_DQBUF, &mut buf).map_err(|e| read_err(gone_hint(&e)))?;
        let mapped = &self.buffers[buf.index as usize];
        // SAFETY: the driver filled this mapping and keeps off it until it is queued again.
        let data = unsafe { std::slice::from_raw_parts(mapped.ptr as *const u8, mapped.len) };
        let data = &data[..(buf.bytesused as usize).min(mapped.len)];
        let monotonic = buf.flags & raw::BUF_FLAG_TIMESTAMP_MASK == raw::BUF_FLAG_TIMESTAMP_MONOTONIC;
        let timestamp_ns =
            monotonic.then(|| buf.timestamp.tv_sec as u64 * 1_000_000_000 + buf.timestamp.tv_usec as u64 * 1_000);
        let out = f(RawFrame {
            data,
            timestamp_ns,
            sequence: buf.sequence,
            corrupted: buf.flags & raw::BUF_FLAG_ERROR != 0,
            format: self.format,
            width: self.width as usize,
            height: self.height as usize,
            stride: self.stride as usize,
        });
        raw::ioctl(fd, raw::VIDIOC_QBUF, &mut buf).map_err(|e| read_err(gone_hint(&e)))?;
        Ok(Some(out))
    }
}

impl Drop for V4l2Capture {
    fn drop(&mut self) {
        let fd = self.device.as_raw_fd();
        let _ = raw::ioctl(fd, raw::VIDIOC_STREAMOFF, &mut { raw::BUF_TYPE_VIDEO_CAPTURE as libc::c_int });
        for m in &self.buffers {
            // SAFETY: mapped in `start` with this length.
            unsafe { libc::munmap(m.ptr, m.len) };
        }
    }
}

/// `v4l2-ctl`'s name for a control: lower case, runs of other characters as `_`.
pub fn control_name(label: &str) -> String {
    let mut out = String::new();
    for c in label.chars() {
        if c.is_ascii_alphanumeric() {
            out.push(c.to_ascii_lowercase());
        } else if !out.ends_with('_') && !out.is_empty() {
            out.push('_');
        }
    }
    out.trim_end_matches('_').to_string()
}

/// The order controls are set in: the automatic modes first, since a
/// manual value is refused while its automatic mode is on.
pub fn control_order(controls: &BTreeMap<String, i64>) -> Vec<(&String, i64)> {
    let mut v: Vec<_> = controls.iter().map(|(k, v)| (k, *v)).collect();
    v.sort_by_key(|(k, _)| !k.contains("auto"));
    v
}

fn set_controls(device: &mut linuxvideo::Device, controls: &BTreeMap<String, i64>) -> Result<(), String> {
    if controls.is_empty() {
        return Ok(());
    }
    let known: Vec<linuxvideo::controls::ControlDesc> = device.controls().filter_map(|c| c.ok()).collect();
    for (name, value) in control_order(controls) {
        let Some(desc) = known.iter().find(|c| control_name(c.name()) == *name) else {
            let names: Vec<String> = known.iter().map(|c| control_name(c.name())).collect();
            return Err(format!("control `{name}`: the device has no such control; it has {}", names.join(", ")));
        };
        let (lo, hi) = (i64::from(desc.minimum()), i64::from(desc.maximum()));
        if !(lo..=hi).contains(&value) {
            return Err(format!("control `{name}` = {value} is outside the device's {lo}…{hi}"));
        }
        device
            .write_control_raw(desc.id(), value as i32)
            .map_err(|e| format!("setting control `{name}` = {value}: {e}"))?;
    }
    Ok(())
}

fn open_hint(e: &io::Error) -> String {
    match e.raw_os_error() {
        Some(libc::ENOENT) => format!("{e} (is it plugged in? `foresight camera list` shows the cameras there are)"),
        Some(libc::ENOTTY) => format!("{e}: not a V4L2 device"),
        Some(libc::EACCES) => {
            format!("{e} (add yourself to the `video` group: sudo usermod -aG video $USER, then log in again)")
        }
        _ => e.to_string(),
    }
}

fn busy_hint(e: &io::Error) -> String {
    match e.raw_os_error() {
        Some(libc::EBUSY) => format!("{e} (another program has the camera open: `fuser {}` names it)", "/dev/video*"),
        _ => e.to_string(),
    }
}

fn gone_hint(e: &io::Error) -> String {
    match e.raw_os_error() {
        Some(libc::ENODEV) | Some(libc::EIO) => format!("{e}: the device is gone (unplugged?)"),
        _ => e.to_string(),
    }
}

impl std::fmt::Debug for V4l2Capture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "V4l2Capture({}, {}×{} {:?} at {} fps)",
            self.path.display(),
            self.width,
            self.height,
            self.format,
            self.fps
        )
    }
}

/// The kernel's streaming structures and requests (`linux/videodev2.h`), for
/// 64-bit Linux.
mod raw {
    use std::io;

    pub const BUF_TYPE_VIDEO_CAPTURE: u32 = 1;
    pub const MEMORY_MMAP: u32 = 1;
    pub const BUF_FLAG_ERROR: u32 = 0x0040;
    pub const BUF_FLAG_TIMESTAMP_MASK: u32 = 0xe000;
    pub const BUF_FLAG_TIMESTAMP_MONOTONIC: u32 = 0x2000;

    #[repr(C)]
    #[derive(Default)]
    pub struct RequestBuffers {
        pub count: u32,
        pub type_: u32,
        pub memory: u32,
        pub capabilities: u32,
        pub flags: u8,
        pub reserved: [u8; 3],
    }

    #[repr(C)]
    #[derive(Default, Clone, Copy)]
    pub struct Timecode {
        pub type_: u32,
        pub flags: u32,
        pub frames: u8,
        pub seconds: u8,
        pub minutes: u8,
        pub hours: u8,
        pub userbits: [u8; 4],
    }

    #[repr(C)]
    #[derive(Clone, Copy)]
    pub union BufferMemory {
        pub offset: u32,
        pub userptr: libc::c_ulong,
        pub fd: i32,
    }

    #[repr(C)]
    pub struct Buffer {
        pub index: u32,
        pub type_: u32,
        pub bytesused: u32,
        pub flags: u32,
        pub field: u32,
        pub timestamp: libc::timeval,
        pub timecode: Timecode,
        pub sequence: u32,
        pub memory: u32,
        pub m: BufferMemory,
        pub length: u32,
        pub reserved2: u32,
        pub request_fd: i32,
    }

    impl Buffer {
        pub fn new(index: u32) -> Self {
            Buffer {
                index,
                type_: BUF_TYPE_VIDEO_CAPTURE,
                bytesused: 0,
                flags: 0,
                field: 0,
                timestamp: libc::timeval { tv_sec: 0, tv_usec: 0 },
                timecode: Timecode::default(),
                sequence: 0,
                memory: MEMORY_MMAP,
                m: BufferMemory { userptr: 0 },
                length: 0,
                reserved2: 0,
                request_fd: 0,
            }
        }
    }

    #[cfg(target_pointer_width = "64")]
    const _: () = {
        assert!(std::mem::size_of::<RequestBuffers>() == 20);
        assert!(std::mem::size_of::<Buffer>() == 88);
    };

    const fn request(dir: u64, nr: u64, size: usize) -> u64 {
        (dir << 30) | ((size as u64) << 16) | ((b'V' as u64) << 8) | nr
    }
    const READ_WRITE: u64 = 3;
    const WRITE: u64 = 1;
    pub const VIDIOC_REQBUFS: u64 = request(READ_WRITE, 8, std::mem::size_of::<RequestBuffers>());
    pub const VIDIOC_QUERYBUF: u64 = request(READ_WRITE, 9, std::mem::size_of::<Buffer>());
    pub const VIDIOC_QBUF: u64 = request(READ_WRITE, 15, std::mem::size_of::<Buffer>());
    pub const VIDIOC_DQBUF: u64 = request(READ_WRITE, 17, std::mem::size_of::<Buffer>());
    pub const VIDIOC_STREAMON: u64 = request(WRITE, 18, std::mem::size_of::<libc::c_int>());
    pub const VIDIOC_STREAMOFF: u64 = request(WRITE, 19, std::mem::size_of::<libc::c_int>());

    /// One request, retried when a signal interrupts it.
    pub fn ioctl<T>(fd: libc::c_int, request: u64, arg: &mut T) -> io::Result<()> {
        loop {
            // SAFETY: `arg` is the structure `request` names, valid and writable.
            let r = unsafe { libc::ioctl(fd, request as _, arg as *mut T) };
            if r != -1 {
                return Ok(());
            }
            let e = io::Error::last_os_error();
            if e.kind() != io::ErrorKind::Interrupted {
                return Err(e);
            }
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn request_numbers_are_the_kernels() {
            // From linux/videodev2.h on x86-64 and aarch64.
            assert_eq!(VIDIOC_REQBUFS, 0xC014_5608);
            assert_eq!(VIDIOC_QUERYBUF, 0xC058_5609);
            assert_eq!(VIDIOC_QBUF, 0xC058_560F);
            assert_eq!(VIDIOC_DQBUF, 0xC058_5611);
            assert_eq!(VIDIOC_STREAMON, 0x4004_5612);
            assert_eq!(VIDIOC_STREAMOFF, 0x4004_5613);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_names_are_v4l2_ctls() {
        assert_eq!(control_name("Exposure Time, Absolute"), "exposure_time_absolute");
        assert_eq!(control_name("White Balance, Automatic"), "white_balance_automatic");
        assert_eq!(control_name("Focus, Automatic Continuous"), "focus_automatic_continuous");
        assert_eq!(control_name("Auto Exposure"), "auto_exposure");
    }

    #[test]
    fn automatic_modes_are_set_before_manual_values() {
        let c: BTreeMap<String, i64> = [
            ("focus_absolute", 0),
            ("focus_automatic_continuous", 0),
            ("exposure_time_absolute", 157),
            ("auto_exposure", 1),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        let order: Vec<&str> = control_order(&c).into_iter().map(|(k, _)| k.as_str()).collect();
        assert_eq!(order, ["auto_exposure", "focus_automatic_continuous", "exposure_time_absolute", "focus_absolute"]);
    }

    #[test]
    fn a_missing_device_says_so_with_the_hint() {
        let req = V4l2Request {
            device: PathBuf::from("/dev/v4l/by-id/no-such-camera"),
            format: V4l2PixelFormat::Mjpeg,
            width: 640,
            height: 480,
            fps: 30.0,
            controls: BTreeMap::new(),
        };
        let e = V4l2Capture::open("top", &req).unwrap_err().to_string();
        assert!(e.contains("camera `top`: cannot open `/dev/v4l/by-id/no-such-camera`"), "{e}");
        assert!(e.contains("is it plugged in? `foresight camera list`"), "{e}");
    }
}
