//! What the machine's V4L2 capture devices offer (pixel formats, frame sizes
//! and rates, like `v4l2-ctl --list-formats-ext`), for `foresight camera
//! list` and for checking a setup's mode against its device before FFmpeg
//! opens it. Probing goes through `linuxvideo` (plain ioctls, no bindgen);
//! what a device offers is plain data, so the checks are tested on
//! descriptions written by hand.

use std::path::{Path, PathBuf};

use serde::Serialize;

/// One capture device and every mode it offers.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct V4l2Device {
    pub path: PathBuf,
    /// Its stable names under `/dev/v4l/by-id/` and `/dev/v4l/by-path/`.
    pub links: Vec<PathBuf>,
    pub card: String,
    pub driver: String,
    pub bus_info: String,
    pub formats: Vec<V4l2Format>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct V4l2Format {
    /// The four-character code: `YUYV`, `MJPG`, `H264`, …
    pub fourcc: String,
    pub description: String,
    pub modes: Vec<V4l2Mode>,
}

/// A frame size and its rates (frames per second, fastest first); a
/// stepwise device lists its smallest and largest sizes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct V4l2Mode {
    pub width: u32,
    pub height: u32,
    pub fps: Vec<f64>,
}

/// FFmpeg's `input_format` names for the codes UVC cameras use.
const FFMPEG_NAMES: [(&str, &str); 6] =
    [("mjpeg", "MJPG"), ("yuyv422", "YUYV"), ("h264", "H264"), ("nv12", "NV12"), ("rgb24", "RGB3"), ("gray", "GREY")];

/// The four-character code for FFmpeg's `input_format` name (or a code given as such).
pub fn fourcc_for(ffmpeg_name: &str) -> Option<&'static str> {
    FFMPEG_NAMES
        .iter()
        .find(|(n, c)| n.eq_ignore_ascii_case(ffmpeg_name) || c.eq_ignore_ascii_case(ffmpeg_name))
        .map(|(_, c)| *c)
}

fn ffmpeg_name(fourcc: &str) -> Option<&'static str> {
    FFMPEG_NAMES.iter().find(|(_, c)| *c == fourcc).map(|(n, _)| *n)
}

/// What a setup asks of a device (FFmpeg's `input_options`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WantedMode {
    /// `input_format`: `mjpeg`, `yuyv422`, …
    pub format: Option<String>,
    /// `video_size`: `640x480`.
    pub size: Option<(u32, u32)>,
    /// `framerate`.
    pub fps: Option<f64>,
}

impl WantedMode {
    /// From a camera's `input_options`; a malformed value is named.
    pub fn from_options(options: &std::collections::BTreeMap<String, String>) -> Result<Self, String> {
        let size = match options.get("video_size") {
            Some(s) => {
                let parsed =
                    s.split_once('x').and_then(|(w, h)| Some((w.trim().parse().ok()?, h.trim().parse().ok()?)));
                Some(parsed.ok_or_else(|| format!("input_options.video_size = \"{s}\" is not WIDTHxHEIGHT"))?)
            }
            None => None,
        };
        let fps = match options.get("framerate") {
            Some(f) => {
                Some(f.trim().parse().map_err(|_| format!("input_options.framerate = \"{f}\" is not a number"))?)
            }
            None => None,
        };
        Ok(Self { format: options.get("input_format").cloned(), size, fps })
    }
}

impl V4l2Device {
    /// Whether the device offers `want`; if not, what it does offer, in a
    /// line fit for an error.
    pub fn check(&self, want: &WantedMode) -> Result<(), String> {
        let formats: Vec<&V4l2Format> = match &want.format {
            Some(name) => {
                let code = fourcc_for(name);
                let found: Vec<_> = self.formats.iter().filter(|f| Some(f.fourcc.as_str()) == code).collect();
                if found.is_empty() {
                    let offered: Vec<String> = self.formats.iter().map(|f| f.ffmpeg_label()).collect();
                    return Err(format!(
                        "{} ({}) has no `{name}` format; it offers {}",
                        self.path.display(),
                        self.card,
                        offered.join(", ")
                    ));
                }
                found
            }
            None => self.formats.iter().collect(),
        };
        let fits = |m: &V4l2Mode| {
            want.size.is_none_or(|(w, h)| m.width == w && m.height == h)
                && want.fps.is_none_or(|f| m.fps.iter().any(|r| (r - f).abs() < 0.01 * f))
        };
        if formats.iter().any(|f| f.modes.iter().any(fits)) {
            return Ok(());
        }
        let asked = match (want.size, want.fps) {
            (Some((w, h)), Some(f)) => format!("{w}x{h} at {f} fps"),
            (Some((w, h)), None) => format!("{w}x{h}"),
            (None, Some(f)) => format!("{f} fps"),
            (None, None) => "a mode".into(),
        };
        let offered: Vec<String> =
            formats.iter().map(|f| format!("{}: {}", f.ffmpeg_label(), f.modes_text())).collect();
        Err(format!("{} ({}) does not offer {asked}; it offers {}", self.path.display(), self.card, offered.join("; ")))
    }

    /// A `[[camera]]` for this device: its stable name, and MJPEG at
    /// 640x480 and 30 fps where it offers them (UVC webcams carry 30 fps
    /// uncompressed only at small sizes on USB 2), else its first mode.
    pub fn suggested_camera(&self, name: &str) -> String {
        let source = self
            .links
            .iter()
            .find(|l| l.to_string_lossy().contains("/by-id/"))
            .or(self.links.first())
            .unwrap_or(&self.path);
        let preferred = ["MJPG", "YUYV"].iter().find_map(|code| {
            let f = self.formats.iter().find(|f| f.fourcc == *code)?;
            let m = f.modes.iter().find(|m| (m.width, m.height) == (640, 480)).or(f.modes.first())?;
            Some((f, m))
        });
        let any = || self.formats.iter().find_map(|f| Some((f, f.modes.first()?)));
        let mut text = format!(
            "[[camera]]\nname = \"{name}\"\ndriver = \"video\"\nsource = \"{}\"\ninput_format = \"v4l2\"\n",
            source.display()
        );
        if let Some((f, m)) = preferred.or_else(any) {
            let fps = m.fps.iter().copied().find(|r| (r - 30.0).abs() < 0.5).or(m.fps.first().copied()).unwrap_or(30.0);
            let format = ffmpeg_name(&f.fourcc).map(|n| format!("input_format = \"{n}\", ")).unwrap_or_default();
            text += &format!(
                "input_options = {{ {format}video_size = \"{}x{}\", framerate = \"{fps}\" }}\nwidth = {}\nheight = {}\nfps = {fps:?}\n",
                m.width, m.height, m.width, m.height
            );
        }
        text
    }
}

impl V4l2Format {
    fn ffmpeg_label(&self) -> String {
        match ffmpeg_name(&self.fourcc) {
            Some(n) => format!("{n} ({})", self.fourcc),
            None => self.fourcc.clone(),
        }
    }

    /// `640x480 @ 30/15 fps, 1280x720 @ 10 fps`.
    pub fn modes_text(&self) -> String {
        let mode = |m: &V4l2Mode| {
            let rates: Vec<String> = m.fps.iter().map(|f| format!("{f}")).collect();
            format!("{}x{} @ {} fps", m.width, m.height, rates.join("/"))
        };
        self.modes.iter().map(mode).collect::<Vec<_>>().join(", ")
    }
}

/// Every video capture device, with the problems met on the way (a device
/// that could not be opened or asked is named, the others still listed).
pub fn list() -> (Vec<V4l2Device>, Vec<String>) {
    let (mut devices, mut problems) = (Vec::new(), Vec::new());
    let entries = match linuxvideo::list() {
        Ok(e) => e,
        Err(e) => return (devices, vec![format!("listing /dev: {e}")]),
    };
    for entry in entries {
        match entry.and_then(describe) {
            Ok(Some(d)) => devices.push(d),
            Ok(None) => {}
            Err(e) => problems.push(e.to_string()),
        }
    }
    devices.sort_by(|a, b| a.path.cmp(&b.path));
    (devices, problems)
}

/// The device at `path` (a `/dev/video*` node or a link to one); None when
/// it is not a capture device (UVC cameras also make a metadata node).
pub fn probe(path: &Path) -> std::io::Result<Option<V4l2Device>> {
    describe(linuxvideo::Device::open(path)?)
}

fn describe(device: linuxvideo::Device) -> std::io::Result<Option<V4l2Device>> {
    use linuxvideo::format::{FrameIntervals, FrameSizes};
    use linuxvideo::{BufType, CapabilityFlags};

    let caps = device.capabilities()?;
    if !caps.device_capabilities().contains(CapabilityFlags::VIDEO_CAPTURE) {
        return Ok(None);
    }
    let path = device.path()?;
    let fps_of = |iv: &FrameIntervals| -> Vec<f64> {
        let rate = |f: linuxvideo::Fract| f64::from(f.denominator()) / f64::from(f.numerator().max(1));
        let mut v = match iv {
            FrameIntervals::Discrete(list) => list.iter().map(|i| rate(*i.fract())).collect(),
            FrameIntervals::Stepwise(s) | FrameIntervals::Continuous(s) => vec![rate(*s.min()), rate(*s.max())],
        };
        v.sort_by(|a, b| b.total_cmp(a));
        v.dedup();
        v
    };
    let mut formats = Vec::new();
    for desc in device.formats(BufType::VIDEO_CAPTURE) {
        let desc = desc?;
        let pixel = desc.pixel_format();
        let sizes: Vec<(u32, u32)> = match device.frame_sizes(pixel)? {
            FrameSizes::Discrete(list) => list.iter().map(|s| (s.width(), s.height())).collect(),
            FrameSizes::Stepwise(s) | FrameSizes::Continuous(s) => {
                vec![(s.min_width(), s.min_height()), (s.max_width(), s.max_height())]
            }
        };
        let mut modes = Vec::new();
        for (width, height) in sizes {
            let fps = device.frame_intervals(pixel, width, height).map(|iv| fps_of(&iv)).unwrap_or_default();
            modes.push(V4l2Mode { width, height, fps });
        }
        formats.push(V4l2Format { fourcc: pixel.to_string(), description: desc.description().to_string(), modes });
    }
    Ok(Some(V4l2Device {
        links: stable_links(&path),
        path,
        card: caps.card().to_string(),
        driver: caps.driver().to_string(),
        bus_info: caps.bus_info().to_string(),
        formats,
    }))
}

/// The udev links under `/dev/v4l/` that resolve to `device`.
fn stable_links(device: &Path) -> Vec<PathBuf> {
    let target = std::fs::canonicalize(device).unwrap_or_else(|_| device.to_owned());
    let mut links = Vec::new();
    for dir in ["/dev/v4l/by-id", "/dev/v4l/by-path"] {
        let Ok(entries) = std::fs::read_dir(dir) else { continue };
        for e in entries.flatten() {
            if std::fs::canonicalize(e.path()).is_ok_and(|t| t == target) {
                links.push(e.path());
            }
        }
    }
    links.sort();
    links
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A C922-like webcam: YUYV at small sizes only at 30 fps, MJPEG up to 1080p.
    fn c922() -> V4l2Device {
        let mode = |width, height, fps: &[f64]| V4l2Mode { width, height, fps: fps.to_vec() };
        V4l2Device {
            path: "/dev/video0".into(),
            links: vec!["/dev/v4l/by-id/usb-046d_C922_Pro_Stream_Webcam_A1B2-video-index0".into()],
            card: "C922 Pro Stream Webcam".into(),
            driver: "uvcvideo".into(),
            bus_info: "usb-0000:00:14.0-2".into(),
            formats: vec![
                V4l2Format {
                    fourcc: "YUYV".into(),
                    description: "YUYV 4:2:2".into(),
                    modes: vec![mode(640, 480, &[30.0, 15.0]), mode(1280, 720, &[10.0, 5.0])],
                },
                V4l2Format {
                    fourcc: "MJPG".into(),
                    description: "Motion-JPEG".into(),
                    modes: vec![mode(640, 480, &[30.0]), mode(1920, 1080, &[30.0])],
                },
            ],
        }
    }

    fn want(format: Option<&str>, size: Option<(u32, u32)>, fps: Option<f64>) -> WantedMode {
        WantedMode { format: format.map(str::to_string), size, fps }
    }

    #[test]
    fn a_mode_the_device_offers_passes_and_one_it_does_not_lists_what_it_does() {
        let d = c922();
        assert_eq!(d.check(&want(Some("mjpeg"), Some((1920, 1080)), Some(30.0))), Ok(()));
        assert_eq!(d.check(&want(None, Some((1280, 720)), None)), Ok(()));
        let e = d.check(&want(Some("yuyv422"), Some((1280, 720)), Some(30.0))).unwrap_err();
        assert!(e.contains("/dev/video0 (C922 Pro Stream Webcam) does not offer 1280x720 at 30 fps"), "{e}");
        assert!(e.contains("yuyv422 (YUYV): 640x480 @ 30/15 fps, 1280x720 @ 10/5 fps"), "{e}");
        let e = d.check(&want(Some("h264"), None, None)).unwrap_err();
        assert!(e.contains("has no `h264` format; it offers yuyv422 (YUYV), mjpeg (MJPG)"), "{e}");
    }

    #[test]
    fn input_options_read_as_a_wanted_mode_and_bad_ones_are_named() {
        let opts = |pairs: &[(&str, &str)]| pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        let w = WantedMode::from_options(&opts(&[("video_size", "640x480"), ("framerate", "30")])).unwrap();
        assert_eq!(w, want(None, Some((640, 480)), Some(30.0)));
        let e = WantedMode::from_options(&opts(&[("video_size", "640")])).unwrap_err();
        assert!(e.contains("video_size = \"640\" is not WIDTHxHEIGHT"), "{e}");
    }

    #[test]
    fn the_suggested_camera_uses_the_stable_name_and_mjpeg_at_640x480() {
        let text = c922().suggested_camera("top");
        assert!(
            text.contains("source = \"/dev/v4l/by-id/usb-046d_C922_Pro_Stream_Webcam_A1B2-video-index0\""),
            "{text}"
        );
        assert!(text.contains("input_format = \"mjpeg\", video_size = \"640x480\", framerate = \"30\""), "{text}");
        // It is a camera this project's setups accept.
        let setup: toml::Value = toml::from_str(&text).unwrap();
        assert_eq!(setup["camera"][0]["fps"].as_float(), Some(30.0));
    }
}
