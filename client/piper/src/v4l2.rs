//! V4L2 cameras (UVC webcams, the RealSense colour node) by memory-mapped
//! streaming, with nothing but `libc` ioctls: the `v4l` crate's backends
//! need libv4l or libclang (bindgen) at build time, which this project does
//! not assume. Behind the `v4l2` feature, Linux, 64-bit only.
//!
//! A capture thread of its own dequeues, decodes (MJPEG or YUYV) and keeps
//! the newest frame; `grab` only takes it, so the control thread never
//! waits on the camera.

use std::ffi::CString;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use image::RgbImage;

use super::camera::{CameraConfig, CameraError, CameraSource, PixelFormat};
use super::pixfmt::{decode_mjpeg, yuyv_to_rgb};

#[cfg(not(target_pointer_width = "64"))]
compile_error!(
    "the v4l2 feature supports 64-bit Linux only (the ioctl structs are laid out for it)"
);

// --- the kernel ABI (linux/videodev2.h), as checked against the header on x86_64 ---

const fn fourcc(c: &[u8; 4]) -> u32 {
    (c[0] as u32) | (c[1] as u32) << 8 | (c[2] as u32) << 16 | (c[3] as u32) << 24
}
const PIX_MJPEG: u32 = fourcc(b"MJPG");
const PIX_YUYV: u32 = fourcc(b"YUYV");
const BUF_TYPE_VIDEO_CAPTURE: u32 = 1;
const MEMORY_MMAP: u32 = 1;
const FIELD_ANY: u32 = 0;
const CAP_VIDEO_CAPTURE: u32 = 0x0000_0001;
const CAP_STREAMING: u32 = 0x0400_0000;
const CAP_DEVICE_CAPS: u32 = 0x8000_0000;

/// `_IOC(dir, 'V', nr, size)` as on x86 and arm.
const fn ioc(dir: u64, nr: u64, size: usize) -> u64 {
    dir << 30 | (size as u64) << 16 | (b'V' as u64) << 8 | nr
}
const IOC_WRITE: u64 = 1;
const IOC_READ: u64 = 2;
const QUERYCAP: u64 = ioc(IOC_READ, 0, std::mem::size_of::<Capability>());
const S_FMT: u64 = ioc(IOC_READ | IOC_WRITE, 5, std::mem::size_of::<Format>());
const REQBUFS: u64 = ioc(
    IOC_READ | IOC_WRITE,
    8,
    std::mem::size_of::<RequestBuffers>(),
);
const QUERYBUF: u64 = ioc(IOC_READ | IOC_WRITE, 9, std::mem::size_of::<Buffer>());
const QBUF: u64 = ioc(IOC_READ | IOC_WRITE, 15, std::mem::size_of::<Buffer>());
const DQBUF: u64 = ioc(IOC_READ | IOC_WRITE, 17, std::mem::size_of::<Buffer>());
const STREAMON: u64 = ioc(IOC_WRITE, 18, std::mem::size_of::<libc::c_int>());
const STREAMOFF: u64 = ioc(IOC_WRITE, 19, std::mem::size_of::<libc::c_int>());
const S_PARM: u64 = ioc(IOC_READ | IOC_WRITE, 22, std::mem::size_of::<StreamParm>());

#[repr(C)]
#[derive(Default)]
struct Capability {
    driver: [u8; 16],
    card: [u8; 32],
    bus_info: [u8; 32],
    version: u32,
    capabilities: u32,
    device_caps: u32,
    reserved: [u32; 3],
}

#[repr(C)]
#[derive(Default, Clone, Copy)]
struct PixFormat {
    width: u32,
    height: u32,
    pixelformat: u32,
    field: u32,
    bytesperline: u32,
    sizeimage: u32,
    colorspace: u32,
    priv_: u32,
    flags: u32,
    ycbcr_enc: u32,
    quantization: u32,
    xfer_func: u32,
}

/// The `fmt` union: 200 bytes, 8-aligned (it holds pointers on 64-bit).
#[repr(C, align(8))]
struct FormatUnion {
    pix: PixFormat,
    rest: [u8; 200 - std::mem::size_of::<PixFormat>()],
}

#[repr(C)]
struct Format {
    type_: u32,
    fmt: FormatUnion,
}

#[repr(C)]
#[derive(Default)]
struct RequestBuffers {
    count: u32,
    type_: u32,
    memory: u32,
    capabilities: u32,
    flags: u8,
    reserved: [u8; 3],
}

/// `struct timeval` on 64-bit Linux.
#[repr(C)]
#[derive(Default)]
struct Timeval {
    sec: i64,
    usec: i64,
}

#[repr(C)]
#[derive(Default)]
struct Timecode {
    type_: u32,
    flags: u32,
    frames: u8,
    seconds: u8,
    minutes: u8,
    hours: u8,
    userbits: [u8; 4],
}

#[repr(C)]
#[derive(Default)]
struct Buffer {
    index: u32,
    type_: u32,
    bytesused: u32,
    flags: u32,
    field: u32,
    timestamp: Timeval,
    timecode: Timecode,
    sequence: u32,
    memory: u32,
    /// The `m` union; for MMAP buffers its low 32 bits are `offset`.
    m: u64,
    length: u32,
    reserved2: u32,
    request_fd: i32,
}

#[repr(C)]
struct StreamParm {
    type_: u32,
    capability: u32,
    capturemode: u32,
    timeperframe_num: u32,
    timeperframe_den: u32,
    extendedmode: u32,
    readbuffers: u32,
    rest: [u8; 200 - 24],
}

const _: () = {
    assert!(std::mem::size_of::<Capability>() == 104);
    assert!(std::mem::size_of::<PixFormat>() == 48);
    assert!(std::mem::size_of::<Format>() == 208);
    assert!(std::mem::size_of::<RequestBuffers>() == 20);
    assert!(std::mem::size_of::<Buffer>() == 88);
    assert!(std::mem::offset_of!(Buffer, m) == 64);
    assert!(std::mem::size_of::<StreamParm>() == 204);
};

// --- the device ---

struct Fd(libc::c_int);

impl Drop for Fd {
    fn drop(&mut self) {
        // SAFETY: we own the descriptor.
        unsafe { libc::close(self.0) };
    }
}

/// One mmap'ed driver buffer.
struct Mapped {
    ptr: *mut libc::c_void,
    len: usize,
}

impl Drop for Mapped {
    fn drop(&mut self) {
        // SAFETY: mapped by us with this length, unmapped once.
        unsafe { libc::munmap(self.ptr, self.len) };
    }
}

// SAFETY: the mapping is only read by the capture thread that owns it.
unsafe impl Send for Mapped {}

fn xioctl<T>(fd: &Fd, req: u64, arg: &mut T) -> std::io::Result<()> {
    loop {
        // SAFETY: `arg` is the struct `req` is defined with (sizes asserted above).
        let r = unsafe { libc::ioctl(fd.0, req as _, arg as *mut T) };
        if r != -1 {
            return Ok(());
        }
        let e = std::io::Error::last_os_error();
        if e.kind() != std::io::ErrorKind::Interrupted {
            return Err(e);
        }
    }
}

/// An open, streaming device; owned by the capture thread.
struct Device {
    fd: Fd,
    buffers: Vec<Mapped>,
    width: u32,
    height: u32,
    stride: usize,
    format: u32,
    /// The configured size: frames of another size are resized to it here,
    /// off the control thread.
    out: (u32, u32),
}

fn fail(camera: &str, what: String) -> CameraError {
    CameraError::Grab {
        camera: camera.to_string(),
        reason: what,
    }
}

impl Device {
    fn open(cfg: &CameraConfig, path: &str) -> Result<Self, CameraError> {
        let name = &cfg.name;
        let err = |what: &str, e: std::io::Error| fail(name, format!("{path}: {what}: {e}"));
        let c_path = CString::new(path).map_err(|_| fail(name, format!("bad path {path:?}")))?;
        // SAFETY: a valid C string; the descriptor is owned by `Fd`.
        let raw = unsafe { libc::open(c_path.as_ptr(), libc::O_RDWR | libc::O_NONBLOCK) };
        if raw < 0 {
            return Err(err(
                "cannot open the video device",
                std::io::Error::last_os_error(),
            ));
        }
        let fd = Fd(raw);
        let mut cap = Capability::default();
        xioctl(&fd, QUERYCAP, &mut cap).map_err(|e| err("not a V4L2 device", e))?;
        let caps = if cap.capabilities & CAP_DEVICE_CAPS != 0 {
            cap.device_caps
        } else {
            cap.capabilities
        };
        if caps & CAP_VIDEO_CAPTURE == 0 || caps & CAP_STREAMING == 0 {
            return Err(fail(
                name,
                format!("{path}: no streaming video capture (a metadata node?)"),
            ));
        }
        let wanted: &[u32] = match cfg.pixel_format {
            PixelFormat::Auto => &[PIX_MJPEG, PIX_YUYV],
            PixelFormat::Mjpeg => &[PIX_MJPEG],
            PixelFormat::Yuyv => &[PIX_YUYV],
        };
        let mut pix = None;
        for &want in wanted {
            let mut f = Format {
                type_: BUF_TYPE_VIDEO_CAPTURE,
                fmt: FormatUnion {
                    pix: PixFormat {
                        width: cfg.width,
                        height: cfg.height,
                        pixelformat: want,
                        field: FIELD_ANY,
                        ..PixFormat::default()
                    },
                    rest: [0; 152],
                },
            };
            // The driver answers with the nearest format it has.
            if xioctl(&fd, S_FMT, &mut f).is_ok() && f.fmt.pix.pixelformat == want {
                pix = Some(f.fmt.pix);
                break;
            }
        }
        let pix = pix.ok_or_else(|| {
            fail(
                name,
                format!(
                    "{path}: offers none of {:?} at {}x{}",
                    cfg.pixel_format, cfg.width, cfg.height
                ),
            )
        })?;
        if (pix.width, pix.height) != (cfg.width, cfg.height) {
            tracing::info!(camera = %name, got = ?(pix.width, pix.height), "capturing at the camera's nearest size; frames are resized");
        }
        let mut parm = StreamParm {
            type_: BUF_TYPE_VIDEO_CAPTURE,
            capability: 0,
            capturemode: 0,
            timeperframe_num: 1,
            timeperframe_den: cfg.fps,
            extendedmode: 0,
            readbuffers: 0,
            rest: [0; 176],
        };
        if let Err(e) = xioctl(&fd, S_PARM, &mut parm) {
            tracing::warn!(camera = %name, error = %e, "cannot set the frame rate");
        }
        let mut req = RequestBuffers {
            count: 4,
            type_: BUF_TYPE_VIDEO_CAPTURE,
            memory: MEMORY_MMAP,
            ..RequestBuffers::default()
        };
        xioctl(&fd, REQBUFS, &mut req).map_err(|e| err("no mmap streaming", e))?;
        let mut buffers = Vec::new();
        for index in 0..req.count {
            let mut b = Buffer {
                index,
                type_: BUF_TYPE_VIDEO_CAPTURE,
                memory: MEMORY_MMAP,
                ..Buffer::default()
            };
            xioctl(&fd, QUERYBUF, &mut b).map_err(|e| err("QUERYBUF", e))?;
            // SAFETY: the driver's buffer at its offset; unmapped by `Mapped`.
            let ptr = unsafe {
                libc::mmap(
                    std::ptr::null_mut(),
                    b.length as usize,
                    libc::PROT_READ | libc::PROT_WRITE,
                    libc::MAP_SHARED,
                    fd.0,
                    (b.m & 0xFFFF_FFFF) as libc::off_t,
                )
            };
            if ptr == libc::MAP_FAILED {
                return Err(err("mmap", std::io::Error::last_os_error()));
            }
            buffers.push(Mapped {
                ptr,
                len: b.length as usize,
            });
            xioctl(&fd, QBUF, &mut b).map_err(|e| err("QBUF", e))?;
        }
        let mut kind = BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
        xioctl(&fd, STREAMON, &mut kind).map_err(|e| err("STREAMON", e))?;
        Ok(Self {
            fd,
            buffers,
            width: pix.width,
            height: pix.height,
            stride: pix.bytesperline as usize,
            format: pix.pixelformat,
            out: (cfg.width, cfg.height),
        })
    }

    /// The next frame, decoded; `Ok(None)` if none came within `timeout`.
    fn next_frame(&self, timeout: Duration) -> std::io::Result<Option<Result<RgbImage, String>>> {
        let mut p = libc::pollfd {
            fd: self.fd.0,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd.
        let n = unsafe { libc::poll(&mut p, 1, timeout.as_millis() as libc::c_int) };
        if n <= 0 {
            return Ok(None);
        }
        let mut b = Buffer {
            type_: BUF_TYPE_VIDEO_CAPTURE,
            memory: MEMORY_MMAP,
            ..Buffer::default()
        };
        match xioctl(&self.fd, DQBUF, &mut b) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(None),
            Err(e) => return Err(e),
        }
        let frame = self.buffers.get(b.index as usize).map(|m| {
            let used = (b.bytesused as usize).min(m.len);
            // SAFETY: dequeued, so the driver does not write it until QBUF.
            let data = unsafe { std::slice::from_raw_parts(m.ptr as *const u8, used) };
            match self.format {
                PIX_MJPEG => decode_mjpeg(data).map_err(|e| e.to_string()),
                _ => yuyv_to_rgb(data, self.width, self.height, self.stride)
                    .map_err(|e| e.to_string()),
            }
        });
        xioctl(&self.fd, QBUF, &mut b)?;
        let frame = frame.unwrap_or_else(|| Err(format!("buffer index {} unknown", b.index)));
        Ok(Some(frame.map(|img| {
            if img.dimensions() == self.out {
                img
            } else {
                let (w, h) = self.out;
                image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle)
            }
        })))
    }
}

impl Drop for Device {
    fn drop(&mut self) {
        let mut kind = BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
        let _ = xioctl(&self.fd, STREAMOFF, &mut kind);
    }
}

/// The newest frame, or why there is none.
#[derive(Default)]
struct Latest {
    frame: Option<(Instant, RgbImage)>,
    error: Option<String>,
}

/// A V4L2 camera read by its own thread.
pub struct V4l2Camera {
    name: String,
    device: String,
    latest: Arc<Mutex<Latest>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    max_age: Duration,
}

/// How long `open` waits for the first frame.
const FIRST_FRAME_TIMEOUT: Duration = Duration::from_secs(3);

impl V4l2Camera {
    /// Opens `device`, starts streaming and waits for the first frame.
    pub fn open(cfg: &CameraConfig, device: &str) -> Result<Self, CameraError> {
        let dev = Device::open(cfg, device)?;
        let latest = Arc::new(Mutex::new(Latest::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (latest, stop) = (latest.clone(), stop.clone());
            std::thread::Builder::new()
                .name(format!("v4l2-{}", cfg.name))
                .spawn(move || capture(dev, &latest, &stop))
                .map_err(|e| fail(&cfg.name, format!("capture thread: {e}")))?
        };
        let cam = Self {
            name: cfg.name.clone(),
            device: device.to_string(),
            latest,
            stop,
            thread: Some(thread),
            // Several frame periods: a stalled camera is an error, not a still image.
            max_age: Duration::from_secs_f64((10.0 / f64::from(cfg.fps)).max(0.5)),
        };
        let start = Instant::now();
        while start.elapsed() < FIRST_FRAME_TIMEOUT {
            let (ready, error) = {
                let l = cam.latest.lock().unwrap_or_else(|p| p.into_inner());
                (l.frame.is_some(), l.error.clone())
            };
            if ready {
                return Ok(cam);
            }
            if let Some(e) = error {
                return Err(fail(&cam.name, format!("{device}: {e}")));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        Err(fail(
            &cam.name,
            format!("{device}: no frame within {FIRST_FRAME_TIMEOUT:?}"),
        ))
    }
}

fn capture(dev: Device, latest: &Mutex<Latest>, stop: &AtomicBool) {
    while !stop.load(Ordering::Relaxed) {
        let got = dev.next_frame(Duration::from_millis(100));
        let mut l = latest.lock().unwrap_or_else(|p| p.into_inner());
        match got {
            Ok(Some(Ok(img))) => {
                l.frame = Some((Instant::now(), img));
                l.error = None;
            }
            // A corrupt frame now and then is normal for MJPEG over USB.
            Ok(Some(Err(e))) => tracing::debug!(error = %e, "frame dropped"),
            Ok(None) => {}
            Err(e) => {
                l.error = Some(format!("capture failed: {e}"));
                return;
            }
        }
    }
}

impl CameraSource for V4l2Camera {
    fn name(&self) -> &str {
        &self.name
    }

    fn grab(&mut self, _step: u64) -> Result<RgbImage, CameraError> {
        let l = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        match (&l.frame, &l.error) {
            (_, Some(e)) => Err(fail(&self.name, format!("{}: {e}", self.device))),
            (Some((at, img)), None) if at.elapsed() <= self.max_age => Ok(img.clone()),
            (Some((at, _)), None) => Err(fail(
                &self.name,
                format!("{}: no new frame for {:?}", self.device, at.elapsed()),
            )),
            (None, None) => Err(fail(&self.name, format!("{}: no frame yet", self.device))),
        }
    }
}

impl Drop for V4l2Camera {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ioctl_numbers_match_the_kernel_header() {
        // From linux/videodev2.h on x86_64 (printed by a C program).
        assert_eq!(QUERYCAP, 0x8068_5600);
        assert_eq!(S_FMT, 0xc0d0_5605);
        assert_eq!(REQBUFS, 0xc014_5608);
        assert_eq!(QUERYBUF, 0xc058_5609);
        assert_eq!(QBUF, 0xc058_560f);
        assert_eq!(DQBUF, 0xc058_5611);
        assert_eq!(STREAMON, 0x4004_5612);
        assert_eq!(STREAMOFF, 0x4004_5613);
        assert_eq!(S_PARM, 0xc0cc_5616);
        assert_eq!(PIX_MJPEG, 0x4750_4a4d);
    }

    #[test]
    fn a_missing_device_is_named() {
        let cfg = CameraConfig::test_pattern("cam_high", 64, 48);
        match V4l2Camera::open(&cfg, "/dev/video-missing-7") {
            Err(e) => {
                let msg = e.to_string();
                assert!(
                    msg.contains("/dev/video-missing-7") && msg.contains("cam_high"),
                    "{msg}"
                );
            }
            Ok(_) => panic!("opened a missing device"),
        }
    }
}
