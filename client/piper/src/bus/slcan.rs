//! slcan: the ASCII (Lawicel) protocol of serial USB-CAN adapters
//! (CANable, CANtact, USBtin, …), the SDK's `bustype="slcan"`.
//!
//! Host → adapter: `C\r` close, `S8\r` 1 Mbit/s, `O\r` open, `tIIIL<data>\r`
//! send. Adapter → host: `\r` ack, `\x07` (BEL) error, `z\r`/`Z\r` transmit
//! ack, `tIIIL<data>[TTTT]\r` received standard frame (optional timestamp).

use std::collections::VecDeque;
use std::io::{self, ErrorKind, Read, Write};
use std::time::{Duration, Instant};

use super::{BusError, CanBus};
use crate::frame::{CanFrame, MAX_STD_ID};

/// The `Sn` command for a bitrate.
pub fn bitrate_command(bitrate: u32) -> Option<&'static str> {
    Some(match bitrate {
        10_000 => "S0\r",
        20_000 => "S1\r",
        50_000 => "S2\r",
        100_000 => "S3\r",
        125_000 => "S4\r",
        250_000 => "S5\r",
        500_000 => "S6\r",
        800_000 => "S7\r",
        1_000_000 => "S8\r",
        _ => return None,
    })
}

/// `t` + 3 hex id + length digit + data hex + `\r`.
pub fn encode_frame(f: &CanFrame) -> String {
    let mut s = format!("t{:03X}{}", f.id(), f.len());
    for b in f.data() {
        s.push_str(&format!("{b:02X}"));
    }
    s.push('\r');
    s
}

/// What one adapter line means.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum SlcanEvent {
    /// `tIIIL…`: a received standard frame.
    Frame(CanFrame),
    /// Bare `\r`: the last command was accepted.
    Ack,
    /// BEL: the last command was refused.
    Error,
    /// `z\r` / `Z\r`: a transmit was queued.
    TxAck,
    /// Anything else (extended/remote frames, status, version, garbage).
    Other(String),
}

/// Longest line we accept: `t` + 3 + 1 + 16 + 4 (timestamp) = 25; beyond it is noise.
const MAX_LINE: usize = 64;

/// Turns a byte stream, split anywhere, into events.
#[derive(Default)]
pub struct LineReader {
    buf: Vec<u8>,
    overflow: bool,
}

impl LineReader {
    /// Appends the events completed by `bytes` to `out`; a partial line waits
    /// for the next call.
    pub fn push(&mut self, bytes: &[u8], out: &mut VecDeque<SlcanEvent>) {
        for &b in bytes {
            match b {
                b'\r' => {
                    if self.overflow {
                        out.push_back(SlcanEvent::Other("<overlong line>".into()));
                    } else {
                        out.push_back(parse_line(&self.buf));
                    }
                    self.buf.clear();
                    self.overflow = false;
                }
                0x07 => out.push_back(SlcanEvent::Error),
                b'\n' => {}
                _ if self.buf.len() >= MAX_LINE => self.overflow = true,
                _ => self.buf.push(b),
            }
        }
    }
}

fn hex_val(s: &[u8]) -> Option<u32> {
    if s.is_empty() || !s.iter().all(u8::is_ascii_hexdigit) {
        return None;
    }
    u32::from_str_radix(std::str::from_utf8(s).ok()?, 16).ok()
}

fn parse_line(line: &[u8]) -> SlcanEvent {
    let other = || SlcanEvent::Other(String::from_utf8_lossy(line).into_owned());
    match line.first() {
        None => SlcanEvent::Ack,
        Some(b'z' | b'Z') if line.len() == 1 => SlcanEvent::TxAck,
        Some(b't') => parse_std_frame(line)
            .map(SlcanEvent::Frame)
            .unwrap_or_else(other),
        Some(_) => other(),
    }
}

fn parse_std_frame(line: &[u8]) -> Option<CanFrame> {
    let id = hex_val(line.get(1..4)?)?;
    let len = usize::try_from(hex_val(line.get(4..5)?)?).ok()?;
    if id > u32::from(MAX_STD_ID) || len > 8 {
        return None;
    }
    let data_hex = line.get(5..5 + 2 * len)?;
    // What may follow the data is a 4-digit timestamp, nothing else.
    let rest = &line[5 + 2 * len..];
    if !(rest.is_empty() || (rest.len() == 4 && hex_val(rest).is_some())) {
        return None;
    }
    let mut data = [0u8; 8];
    for (i, pair) in data_hex.chunks(2).enumerate() {
        data[i] = u8::try_from(hex_val(pair)?).ok()?;
    }
    CanFrame::new(id as u16, &data[..len]).ok()
}

/// A serial port we can bound reads on. Implemented for serialport's types.
pub trait SerialIo: Read + Write + Send {
    /// Bounds how long a `read` blocks.
    fn set_read_timeout(&mut self, timeout: Duration) -> io::Result<()>;
}

impl SerialIo for Box<dyn serialport::SerialPort> {
    fn set_read_timeout(&mut self, timeout: Duration) -> io::Result<()> {
        self.set_timeout(timeout).map_err(io::Error::from)
    }
}

#[cfg(unix)]
impl SerialIo for serialport::TTYPort {
    fn set_read_timeout(&mut self, timeout: Duration) -> io::Result<()> {
        serialport::SerialPort::set_timeout(self, timeout).map_err(io::Error::from)
    }
}

/// How long the adapter gets to answer `S8`/`O`.
pub const COMMAND_TIMEOUT: Duration = Duration::from_millis(1000);

/// A [`CanBus`] over an slcan adapter on serial port `P`.
pub struct SlcanBus<P: SerialIo> {
    port: P,
    device: String,
    reader: LineReader,
    events: VecDeque<SlcanEvent>,
    /// BELs after transmits: the adapter refused a frame (bus off, buffer full).
    tx_errors: u64,
    ignored_lines: u64,
    open: bool,
}

impl SlcanBus<Box<dyn serialport::SerialPort>> {
    /// Opens `device` (e.g. `/dev/ttyACM0`) and the CAN channel at `bitrate`.
    /// `serial_baud` matters only for real UART adapters; USB CDC ones ignore it.
    pub fn open(device: &str, bitrate: u32, serial_baud: u32) -> Result<Self, BusError> {
        let port = serialport::new(device, serial_baud)
            .timeout(COMMAND_TIMEOUT)
            .open()
            .map_err(|source| BusError::Serial {
                device: device.to_string(),
                source,
            })?;
        Self::with_port(port, device, bitrate)
    }
}

impl<P: SerialIo> SlcanBus<P> {
    /// Runs the open sequence on an already-open port: `C`, `Sn`, `O`.
    pub fn with_port(port: P, device: &str, bitrate: u32) -> Result<Self, BusError> {
        let speed = bitrate_command(bitrate).ok_or_else(|| BusError::Slcan {
            device: device.to_string(),
            reason: format!("bitrate {bitrate} has no slcan S-code (the Piper uses 1000000)"),
        })?;
        let mut bus = Self {
            port,
            device: device.to_string(),
            reader: LineReader::default(),
            events: VecDeque::new(),
            tx_errors: 0,
            ignored_lines: 0,
            open: false,
        };
        // Close first: the adapter may still be open from a previous run, and
        // then refuses `S8`. A BEL here just means it was already closed.
        bus.command("C\r", Duration::from_millis(200)).ok();
        bus.events.clear();
        bus.command(speed, COMMAND_TIMEOUT)?;
        bus.command("O\r", COMMAND_TIMEOUT)?;
        bus.open = true;
        Ok(bus)
    }

    /// Transmits the adapter refused (BEL after a send).
    pub fn tx_errors(&self) -> u64 {
        self.tx_errors
    }

    /// Adapter lines that were neither frames nor acks (see [`SlcanEvent::Other`]).
    pub fn ignored_lines(&self) -> u64 {
        self.ignored_lines
    }

    /// Closes the CAN channel (`C\r`); also done on drop.
    pub fn close(&mut self) -> Result<(), BusError> {
        if self.open {
            self.open = false;
            self.write(b"C\r")?;
        }
        Ok(())
    }

    fn err(&self, reason: impl Into<String>) -> BusError {
        BusError::Slcan {
            device: self.device.clone(),
            reason: reason.into(),
        }
    }

    fn io(&self, source: io::Error) -> BusError {
        BusError::Io {
            bus: self.device.clone(),
            source,
        }
    }

    /// No `flush` (tcdrain) per write: it would block every frame until the
    /// USB transfer completes; the tty layer keeps order anyway.
    fn write(&mut self, bytes: &[u8]) -> Result<(), BusError> {
        self.port.write_all(bytes).map_err(|e| self.io(e))
    }

    /// Reads once, waiting at most `timeout`; false if nothing arrived.
    fn fill(&mut self, timeout: Duration) -> Result<bool, BusError> {
        self.port
            .set_read_timeout(timeout)
            .map_err(|e| self.io(e))?;
        let mut buf = [0u8; 256];
        match self.port.read(&mut buf) {
            Ok(0) => Ok(false),
            Ok(n) => {
                self.reader.push(&buf[..n], &mut self.events);
                Ok(true)
            }
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::TimedOut | ErrorKind::WouldBlock | ErrorKind::Interrupted
                ) =>
            {
                Ok(false)
            }
            Err(e) => Err(self.io(e)),
        }
    }

    /// Sends a configuration command and waits for its ack. Frames that
    /// arrive meanwhile stay queued.
    fn command(&mut self, cmd: &str, timeout: Duration) -> Result<(), BusError> {
        self.write(cmd.as_bytes())?;
        let deadline = super::deadline_after(timeout);
        let shown = cmd.trim_end();
        loop {
            let mut i = 0;
            while i < self.events.len() {
                match self.events[i] {
                    SlcanEvent::Ack => {
                        self.events.remove(i);
                        return Ok(());
                    }
                    SlcanEvent::Error => {
                        self.events.remove(i);
                        return Err(self.err(format!("refused `{shown}` (BEL)")));
                    }
                    _ => i += 1,
                }
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(self.err(format!("no answer to `{shown}` within {timeout:?}")));
            }
            self.fill(left)?;
        }
    }

    /// Next frame among the parsed events, accounting for the rest.
    fn next_frame(&mut self) -> Option<CanFrame> {
        while let Some(ev) = self.events.pop_front() {
            match ev {
                SlcanEvent::Frame(f) => return Some(f),
                SlcanEvent::Ack | SlcanEvent::TxAck => {}
                SlcanEvent::Error => {
                    self.tx_errors += 1;
                    tracing::warn!(device = %self.device, "slcan adapter refused a frame (BEL)");
                }
                SlcanEvent::Other(line) => {
                    self.ignored_lines += 1;
                    tracing::trace!(device = %self.device, %line, "ignored slcan line");
                }
            }
        }
        None
    }
}

impl<P: SerialIo> CanBus for SlcanBus<P> {
    /// Fire and forget: the adapter's ack or BEL is consumed by later reads
    /// (waiting for it would halve the command rate over USB).
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        if !self.open {
            return Err(self.err("channel is closed"));
        }
        self.write(encode_frame(frame).as_bytes())
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, BusError> {
        let deadline = super::deadline_after(timeout);
        loop {
            if let Some(f) = self.next_frame() {
                return Ok(Some(f));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if !self.fill(left)? && left.is_zero() {
                return Ok(None);
            }
            if Instant::now() >= deadline && self.events.is_empty() {
                return Ok(None);
            }
        }
    }
}

impl<P: SerialIo> Drop for SlcanBus<P> {
    fn drop(&mut self) {
        // Best effort: leave the adapter closed for the next user.
        let _ = self.close();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn events(chunks: &[&[u8]]) -> Vec<SlcanEvent> {
        let mut r = LineReader::default();
        let mut out = VecDeque::new();
        for c in chunks {
            r.push(c, &mut out);
        }
        out.into()
    }

    fn f(s: &str) -> CanFrame {
        s.parse().unwrap()
    }

    #[test]
    fn encodes_standard_frames() {
        assert_eq!(
            encode_frame(&f("155#00002CC300002CC3")),
            "t155800002CC300002CC3\r"
        );
        assert_eq!(encode_frame(&f("001#")), "t0010\r");
        assert_eq!(bitrate_command(1_000_000), Some("S8\r"));
        assert_eq!(bitrate_command(42), None);
    }

    #[test]
    fn parses_frames_split_anywhere() {
        let got = events(&[b"t2A580000", b"DEA8FFFFFB2E\rt47", b"1207", b"02\r"]);
        assert_eq!(
            got,
            vec![
                SlcanEvent::Frame(f("2A5#0000DEA8FFFFFB2E")),
                SlcanEvent::Frame(f("471#0702"))
            ]
        );
    }

    #[test]
    fn acks_errors_timestamps_and_junk() {
        let got = events(&[b"\r\x07z\rt1000\rt2A11011234\rT0000015580011223344556677\rV1013\rt2A1\rt8001\rt2A1901\r"]);
        assert_eq!(
            got,
            vec![
                SlcanEvent::Ack,
                SlcanEvent::Error,
                SlcanEvent::TxAck,
                SlcanEvent::Frame(f("100#")),
                SlcanEvent::Frame(f("2A1#01")),
                SlcanEvent::Other("T0000015580011223344556677".into()),
                SlcanEvent::Other("V1013".into()),
                SlcanEvent::Other("t2A1".into()),
                SlcanEvent::Other("t8001".into()),
                SlcanEvent::Other("t2A1901".into()),
            ]
        );
        // 2A1#01 with a timestamp "1234" after it.
        assert!(matches!(
            events(&[b"t2A11011234\r"])[0],
            SlcanEvent::Frame(_)
        ));
        let long = [b'x'; 200];
        assert_eq!(
            events(&[&long, b"\r\r"]),
            vec![SlcanEvent::Other("<overlong line>".into()), SlcanEvent::Ack]
        );
    }

    /// The adapter's side of a pseudo-terminal: answers the open sequence,
    /// checks what the host sends, and sends frames in awkward pieces.
    #[cfg(unix)]
    #[test]
    fn talks_to_an_adapter_over_a_pty() {
        use serialport::{SerialPort, TTYPort};
        use std::sync::mpsc;

        let (mut adapter, host) = TTYPort::pair().expect("pty pair");
        let (seen_tx, seen_rx) = mpsc::channel::<String>();
        let (done_tx, done_rx) = mpsc::channel::<()>();
        let adapter_thread = std::thread::spawn(move || -> io::Result<()> {
            adapter.set_timeout(Duration::from_secs(10))?;
            let mut line = Vec::new();
            let mut byte = [0u8; 1];
            let mut read_line = |adapter: &mut TTYPort| -> io::Result<String> {
                line.clear();
                loop {
                    adapter.read_exact(&mut byte)?;
                    if byte[0] == b'\r' {
                        return Ok(String::from_utf8_lossy(&line).into_owned());
                    }
                    line.push(byte[0]);
                }
            };
            // C on a closed channel: BEL. Then S8 and O: acks.
            assert_eq!(read_line(&mut adapter)?, "C");
            adapter.write_all(b"\x07")?;
            assert_eq!(read_line(&mut adapter)?, "S8");
            // A frame arriving before the ack must not be lost.
            adapter.write_all(b"t2A1801000100000002")?;
            adapter.write_all(b"01\r\r")?;
            assert_eq!(read_line(&mut adapter)?, "O");
            adapter.write_all(b"\r")?;
            // The host's transmit, then our frames in pieces with acks mixed in.
            seen_tx.send(read_line(&mut adapter)?).ok();
            adapter.write_all(b"z\rt2A5800002C")?;
            adapter.flush()?;
            std::thread::sleep(Duration::from_millis(20));
            adapter.write_all(b"C3FFFFD33D\r\x07garbage\rt2A")?;
            adapter.write_all(b"880001388003E84100\r")?;
            assert_eq!(read_line(&mut adapter)?, "C");
            // Stay open until the host is done (a closed pty master fails its I/O).
            let _ = done_rx.recv_timeout(Duration::from_secs(10));
            Ok(())
        });

        let mut bus = SlcanBus::with_port(host, "pty", 1_000_000).expect("open sequence");
        bus.send(&f("471#0702000000000000")).unwrap();
        assert_eq!(
            seen_rx.recv_timeout(Duration::from_secs(10)).unwrap(),
            "t47180702000000000000"
        );
        let wait = Duration::from_secs(10);
        assert_eq!(
            bus.recv_timeout(wait).unwrap(),
            Some(f("2A1#0100010000000201"))
        );
        assert_eq!(
            bus.recv_timeout(wait).unwrap(),
            Some(f("2A5#00002CC3FFFFD33D"))
        );
        assert_eq!(
            bus.recv_timeout(wait).unwrap(),
            Some(f("2A8#0001388003E84100"))
        );
        assert_eq!(bus.tx_errors(), 1);
        assert_eq!(bus.ignored_lines(), 1);
        assert_eq!(bus.recv_timeout(Duration::ZERO).unwrap(), None);
        bus.close().unwrap(); // C
        assert!(bus.send(&f("471#0701")).is_err(), "closed channel");
        done_tx.send(()).ok();
        adapter_thread.join().unwrap().expect("adapter side");
    }

    #[cfg(unix)]
    #[test]
    fn a_refused_bitrate_is_an_error() {
        use serialport::{SerialPort, TTYPort};
        let (mut adapter, host) = TTYPort::pair().expect("pty pair");
        let (done_tx, done_rx) = std::sync::mpsc::channel::<()>();
        let t = std::thread::spawn(move || -> io::Result<()> {
            adapter.set_timeout(Duration::from_secs(10))?;
            let mut buf = [0u8; 3];
            adapter.read_exact(&mut buf[..2])?; // C\r
            adapter.write_all(b"\r")?;
            adapter.read_exact(&mut buf)?; // S8\r
            adapter.write_all(b"\x07")?;
            // Keep our end open until the host has read the answer (once the
            // pty master closes, the host's reads fail instead).
            let _ = done_rx.recv_timeout(Duration::from_secs(10));
            Ok(())
        });
        let err = SlcanBus::with_port(host, "pty", 1_000_000)
            .err()
            .expect("must fail");
        done_tx.send(()).ok();
        assert!(err.to_string().contains("S8"), "{err}");
        t.join().unwrap().unwrap();
    }
}
