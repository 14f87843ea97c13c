//! Frames as PNG files: how a camera feed reaches the planner. A frame is an 8-bit RGB PNG of
//! the network's input size whose red, green and blue channels are the observation's channels
//! 0 (flow A), 1 (flow B) and 2 (the robot), row 0 at the top (y = 8 m), as `pedreg.proto` lays
//! out a `CameraFrame`. Anything else (another size, grey, RGBA, 16-bit, a truncated or corrupt file) is
//! refused with a message that names the frame and what was wrong; it never crashes the planner.

use crate::DeployError;
use std::io::{Cursor, Read};
use std::path::{Path, PathBuf};

/// Channels of every frame: flow A, flow B, robot.
pub const FRAME_CHANNELS: usize = 3;

/// Largest PNG file accepted (a 1024 px RGB frame uncompressed is 3 MiB).
pub const MAX_PNG_BYTES: usize = 16 * 1024 * 1024;

/// One decoded frame: its name (file name or stream index) and CHW u8 data.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraFrame {
    pub name: String,
    pub data: Vec<u8>,
}

/// Decodes one PNG into a CHW u8 observation of `size` × `size`, refusing anything else.
pub fn decode_png(bytes: &[u8], name: &str, size: u32) -> Result<Vec<u8>, DeployError> {
    let bad = |message: String| DeployError::Frame {
        name: name.to_owned(),
        message,
    };
    if bytes.len() > MAX_PNG_BYTES {
        return Err(bad(format!(
            "{} bytes is more than the {MAX_PNG_BYTES} a frame may have",
            bytes.len()
        )));
    }
    let decoder = png::Decoder::new(Cursor::new(bytes));
    let mut reader = decoder
        .read_info()
        .map_err(|e| bad(format!("not a readable PNG ({e})")))?;
    let info = reader.info();
    let (width, height) = (info.width, info.height);
    let (color, depth) = (info.color_type, info.bit_depth);
    if (width, height) != (size, size) {
        return Err(bad(format!(
            "is {width}x{height} px but the network takes {size}x{size}"
        )));
    }
    if color != png::ColorType::Rgb || depth != png::BitDepth::Eight {
        return Err(bad(format!(
            "is {color:?} at {} bits per sample; frames must be 8-bit RGB \
             (red = flow A, green = flow B, blue = robot)",
            depth as u8
        )));
    }
    let s = size as usize;
    let mut rgb = vec![0u8; FRAME_CHANNELS * s * s];
    reader
        .next_frame(&mut rgb)
        .map_err(|e| bad(format!("pixel data is corrupt or truncated ({e})")))?;
    let mut chw = vec![0u8; FRAME_CHANNELS * s * s];
    let plane = s * s;
    for (p, px) in rgb.chunks_exact(FRAME_CHANNELS).enumerate() {
        chw[p] = px[0];
        chw[plane + p] = px[1];
        chw[2 * plane + p] = px[2];
    }
    Ok(chw)
}

/// Encodes a CHW u8 observation of `size` × `size` as an RGB PNG (what [`decode_png`] reads).
pub fn encode_png(chw: &[u8], size: u32) -> Result<Vec<u8>, DeployError> {
    let s = size as usize;
    if chw.len() != FRAME_CHANNELS * s * s {
        return Err(DeployError::ImageSize {
            got: chw.len(),
            expected: FRAME_CHANNELS * s * s,
            channels: FRAME_CHANNELS as u32,
            size,
        });
    }
    let plane = s * s;
    let rgb: Vec<u8> = (0..plane)
        .flat_map(|p| [chw[p], chw[plane + p], chw[2 * plane + p]])
        .collect();
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, size, size);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let encode_err = |e: png::EncodingError| DeployError::Frame {
        name: "<encoder>".into(),
        message: e.to_string(),
    };
    let mut writer = encoder.write_header().map_err(encode_err)?;
    writer.write_image_data(&rgb).map_err(encode_err)?;
    writer.finish().map_err(encode_err)?;
    Ok(out)
}

/// Where frames come from.
pub trait FrameSource: Send {
    /// The next frame; `None` when the source is exhausted. A malformed frame is `Some(Err)`
    /// and the source goes on with the next one.
    fn next_frame(&mut self) -> Option<Result<CameraFrame, DeployError>>;
}

/// The `*.png` files of a directory in name order (a camera feed turned into numbered frames).
/// With `follow`, files that appear later are picked up too, as a camera keeps writing.
#[derive(Debug)]
pub struct PngDir {
    dir: PathBuf,
    size: u32,
    seen: std::collections::BTreeSet<PathBuf>,
    pending: std::collections::VecDeque<PathBuf>,
    follow: Option<std::time::Duration>,
}

impl PngDir {
    /// Lists the directory; an error if it cannot be read.
    pub fn open(dir: impl Into<PathBuf>, size: u32) -> Result<Self, DeployError> {
        let mut source = Self {
            dir: dir.into(),
            size,
            seen: Default::default(),
            pending: Default::default(),
            follow: None,
        };
        source.rescan()?;
        Ok(source)
    }

    /// Keeps waiting for new files, polling every `poll` (the source never ends).
    pub fn follow(mut self, poll: std::time::Duration) -> Self {
        self.follow = Some(poll);
        self
    }

    /// Files not yet delivered.
    pub fn remaining(&self) -> usize {
        self.pending.len()
    }

    fn rescan(&mut self) -> Result<(), DeployError> {
        let entries = std::fs::read_dir(&self.dir).map_err(|e| DeployError::io(&self.dir, e))?;
        let mut new: Vec<PathBuf> = entries
            .filter_map(|entry| entry.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("png")))
            .filter(|p| !self.seen.contains(p))
            .collect();
        new.sort();
        for path in new {
            self.seen.insert(path.clone());
            self.pending.push_back(path);
        }
        Ok(())
    }

    fn read(&self, path: &Path) -> Result<CameraFrame, DeployError> {
        let name = path.file_name().map_or_else(
            || path.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        let bytes = std::fs::read(path).map_err(|e| DeployError::io(path, e))?;
        let data = decode_png(&bytes, &name, self.size)?;
        Ok(CameraFrame { name, data })
    }
}

impl FrameSource for PngDir {
    fn next_frame(&mut self) -> Option<Result<CameraFrame, DeployError>> {
        loop {
            if let Some(path) = self.pending.pop_front() {
                return Some(self.read(&path));
            }
            let poll = self.follow?;
            std::thread::sleep(poll);
            if let Err(e) = self.rescan() {
                return Some(Err(e));
            }
        }
    }
}

/// PNG files one after another on a byte stream (for example `ffmpeg … -f image2pipe -c:v png -`
/// on standard input). Files are split at their `IEND` chunk, so no framing is needed.
pub struct PngStream<R> {
    reader: R,
    size: u32,
    index: u64,
    failed: bool,
}

const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n'];

impl<R: Read + Send> PngStream<R> {
    pub fn new(reader: R, size: u32) -> Self {
        Self {
            reader,
            size,
            index: 0,
            failed: false,
        }
    }

    /// The bytes of the next PNG file; `Ok(None)` at a clean end of stream.
    fn next_file(&mut self) -> Result<Option<Vec<u8>>, String> {
        let mut signature = [0u8; 8];
        match read_full(&mut self.reader, &mut signature) {
            Ok(0) => return Ok(None),
            Ok(8) => {}
            Ok(n) => return Err(format!("stream ended {n} bytes into a PNG signature")),
            Err(e) => return Err(format!("read error: {e}")),
        }
        if signature != PNG_SIGNATURE {
            return Err(format!(
                "does not start with the PNG signature (got {signature:02x?}); the stream must be \
                 PNG files back to back"
            ));
        }
        let mut file = signature.to_vec();
        loop {
            let mut head = [0u8; 8];
            if read_full(&mut self.reader, &mut head).map_err(|e| e.to_string())? != 8 {
                return Err("stream ended inside a PNG file (no IEND chunk)".into());
            }
            let length = u32::from_be_bytes([head[0], head[1], head[2], head[3]]) as usize;
            if file.len() + 12 + length > MAX_PNG_BYTES {
                return Err(format!(
                    "PNG file grows past the {MAX_PNG_BYTES} bytes a frame may have"
                ));
            }
            file.extend_from_slice(&head);
            let start = file.len();
            file.resize(start + length + 4, 0); // data and CRC
            if read_full(&mut self.reader, &mut file[start..]).map_err(|e| e.to_string())?
                != length + 4
            {
                return Err("stream ended inside a PNG chunk".into());
            }
            if &head[4..8] == b"IEND" {
                return Ok(Some(file));
            }
        }
    }
}

impl<R: Read + Send> FrameSource for PngStream<R> {
    fn next_frame(&mut self) -> Option<Result<CameraFrame, DeployError>> {
        if self.failed {
            return None;
        }
        let name = format!("stream #{}", self.index);
        self.index += 1;
        match self.next_file() {
            Ok(None) => None,
            // A broken container leaves no way to find the next file: report it and stop.
            Err(message) => {
                self.failed = true;
                Some(Err(DeployError::Frame { name, message }))
            }
            Ok(Some(bytes)) => {
                Some(decode_png(&bytes, &name, self.size).map(|data| CameraFrame { name, data }))
            }
        }
    }
}

/// Reads until `buf` is full or the stream ends; the count read.
fn read_full(reader: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match reader.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(filled)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(size: u32, seed: u8) -> Vec<u8> {
        (0..3 * size * size)
            .map(|i| (i as u8).wrapping_mul(seed))
            .collect()
    }

    fn png_of(width: u32, height: u32, color: png::ColorType, depth: png::BitDepth) -> Vec<u8> {
        let samples = match color {
            png::ColorType::Grayscale => 1,
            png::ColorType::Rgb => 3,
            png::ColorType::Rgba => 4,
            _ => 2,
        };
        let bytes_per = if depth == png::BitDepth::Sixteen {
            2
        } else {
            1
        };
        let mut out = Vec::new();
        let mut encoder = png::Encoder::new(&mut out, width, height);
        encoder.set_color(color);
        encoder.set_depth(depth);
        let mut writer = encoder.write_header().unwrap();
        writer
            .write_image_data(&vec![7u8; (width * height) as usize * samples * bytes_per])
            .unwrap();
        writer.finish().unwrap();
        out
    }

    #[test]
    fn png_round_trip_keeps_channels_apart() {
        let chw = frame(36, 3);
        let png = encode_png(&chw, 36).unwrap();
        assert_eq!(decode_png(&png, "f", 36).unwrap(), chw);
    }

    #[test]
    fn malformed_frames_are_refused_with_a_message() {
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (
                png_of(40, 36, png::ColorType::Rgb, png::BitDepth::Eight),
                "is 40x36 px but the network takes 36x36",
            ),
            (
                png_of(36, 36, png::ColorType::Rgba, png::BitDepth::Eight),
                "is Rgba at 8 bits",
            ),
            (
                png_of(36, 36, png::ColorType::Grayscale, png::BitDepth::Eight),
                "is Grayscale",
            ),
            (
                png_of(36, 36, png::ColorType::Rgb, png::BitDepth::Sixteen),
                "at 16 bits",
            ),
            (b"hello, not a png".to_vec(), "not a readable PNG"),
        ];
        for (bytes, want) in cases {
            let err = decode_png(&bytes, "bad.png", 36).unwrap_err().to_string();
            assert!(
                err.starts_with("frame bad.png: ") && err.contains(want),
                "{err} (wanted {want})"
            );
        }
        let good = encode_png(&frame(36, 5), 36).unwrap();
        let err = decode_png(&good[..good.len() / 2], "half.png", 36)
            .unwrap_err()
            .to_string();
        assert!(err.contains("half.png"), "{err}");
    }

    #[test]
    fn a_stream_of_pngs_splits_into_frames_and_stops_on_garbage() {
        let frames: Vec<Vec<u8>> = (1..4).map(|s| frame(36, s)).collect();
        let mut bytes = Vec::new();
        for f in &frames {
            bytes.extend(encode_png(f, 36).unwrap());
        }
        bytes.extend(png_of(20, 20, png::ColorType::Rgb, png::BitDepth::Eight));
        bytes.extend(encode_png(&frames[0], 36).unwrap());
        bytes.extend(b"trailing garbage");
        let mut stream = PngStream::new(Cursor::new(bytes), 36);
        for f in &frames {
            assert_eq!(&stream.next_frame().unwrap().unwrap().data, f);
        }
        let err = stream.next_frame().unwrap().unwrap_err().to_string();
        assert!(err.contains("stream #3") && err.contains("20x20"), "{err}");
        assert_eq!(
            stream.next_frame().unwrap().unwrap().data,
            frames[0],
            "goes on after a bad frame"
        );
        let err = stream.next_frame().unwrap().unwrap_err().to_string();
        assert!(err.contains("PNG signature"), "{err}");
        assert!(stream.next_frame().is_none());
    }
}
