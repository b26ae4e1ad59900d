//! Pixel I/O: multi-channel float OpenEXR (the frames of a 3D video) and 8/16-bit PNG
//! (previews and colour images), with atomic writes.
//!
//! EXR goes through the `exr` crate's block layer rather than its image layer so that
//! (de)compression runs on the caller's rayon pool (facesynth's, sized by
//! `set_num_threads`) instead of a pool of the crate's own per call, and so that output
//! bytes are the same for any thread count: blocks are compressed independently and
//! written in increasing line order.
//!
//! Every writer encodes into memory first, then writes a temporary file beside the target,
//! syncs it and renames it over the target: a reader never sees a half-written file, and
//! an error leaves the previous file (or none) in place.

use std::fs::{self, File};
use std::io::{Cursor, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use exr::block::chunk::{Chunk, CompressedBlock, CompressedScanLineBlock};
use exr::block::UncompressedBlock;
use exr::compression::Compression;
use exr::meta::attribute::{ChannelDescription, LineOrder, SampleType, Text};
use exr::meta::header::{Header, LayerAttributes};
use exr::meta::{BlockDescription, Headers};
use exr::prelude::{f16, Vec2};
use ndarray::{Array2, Array3, ArrayView2, ArrayView3};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// The four bytes every OpenEXR file starts with.
const EXR_MAGIC: [u8; 4] = [0x76, 0x2f, 0x31, 0x01];
const PNG_MAGIC: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];
/// Refuse files that claim more samples than this (a corrupt header must not make us
/// allocate terabytes): 2^31 samples is 8 GiB of float32.
const MAX_SAMPLES: usize = 1 << 31;

// ---------------------------------------------------------------------------------------
// Atomic writes

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Writes `bytes` to `path` atomically: a temporary file in the same folder, synced, then
/// renamed over `path`. On any error the temporary file is removed and `path` is untouched.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let name = path
        .file_name()
        .ok_or_else(|| Error::invalid("path", format!("{} does not name a file", path.display())))?;
    let folder = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let serial = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    let temp = folder.join(format!(
        ".{}.tmp-{}-{}",
        name.to_string_lossy(),
        std::process::id(),
        serial
    ));
    let outcome = (|| -> std::io::Result<()> {
        let mut file = File::options().write(true).create_new(true).open(&temp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        drop(file);
        fs::rename(&temp, path)
    })();
    match outcome {
        Ok(()) => {
            // Make the rename itself durable; not every file system supports syncing a
            // folder, and the data is already safe, so a failure here is not an error.
            if let Ok(dir) = File::open(&folder) {
                let _ = dir.sync_all();
            }
            Ok(())
        }
        Err(e) => {
            let _ = fs::remove_file(&temp);
            Err(Error::io(path, e))
        }
    }
}

fn read_all(path: &Path) -> Result<Vec<u8>> {
    fs::read(path).map_err(|e| Error::io(path, e))
}

fn what_it_is(bytes: &[u8]) -> &'static str {
    if bytes.starts_with(&PNG_MAGIC) {
        "a PNG image"
    } else if bytes.starts_with(&EXR_MAGIC) {
        "an OpenEXR image"
    } else if bytes.starts_with(b"\xff\xd8\xff") {
        "a JPEG image"
    } else if bytes.starts_with(b"RIFF") {
        "a RIFF (e.g. WAV) file"
    } else if bytes.starts_with(b"II*\0") || bytes.starts_with(b"MM\0*") {
        "a TIFF image"
    } else if bytes.is_empty() {
        "an empty file"
    } else {
        "an unrecognised format"
    }
}

// ---------------------------------------------------------------------------------------
// EXR

/// Compression of the pixel blocks of an EXR file. All are lossless.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExrCompression {
    /// No compression (fastest, largest).
    None,
    /// Run-length encoding of single lines.
    Rle,
    /// Deflate of single lines (OpenEXR "ZIPS").
    Zips,
    /// Deflate of 16-line blocks (OpenEXR "ZIP"; OpenCV's default).
    Zip,
    /// Wavelet + Huffman of 32-line blocks, best on noisy data.
    Piz,
}

impl ExrCompression {
    /// Parses the names `none`, `rle`, `zips`, `zip`, `piz` (case-insensitive).
    pub fn parse(name: &str) -> Result<Self> {
        Ok(match name.to_ascii_lowercase().as_str() {
            "none" => Self::None,
            "rle" => Self::Rle,
            "zips" => Self::Zips,
            "zip" => Self::Zip,
            "piz" => Self::Piz,
            _ => {
                return Err(Error::invalid(
                    "compression",
                    format!("expected one of 'zip', 'piz', 'zips', 'rle', 'none', got {name:?}"),
                ))
            }
        })
    }

    fn to_exr(self) -> Compression {
        match self {
            Self::None => Compression::Uncompressed,
            Self::Rle => Compression::RLE,
            Self::Zips => Compression::ZIP1,
            Self::Zip => Compression::ZIP16,
            Self::Piz => Compression::PIZ,
        }
    }
}

fn compression_name(c: Compression) -> String {
    match c {
        Compression::Uncompressed => "none".into(),
        Compression::RLE => "rle".into(),
        Compression::ZIP1 => "zips".into(),
        Compression::ZIP16 => "zip".into(),
        Compression::PIZ => "piz".into(),
        other => other.to_string().to_lowercase(),
    }
}

/// How [`encode_exr`] stores the samples.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ExrOptions {
    /// Block compression (lossless).
    pub compression: ExrCompression,
    /// Store float16 instead of float32 samples.
    pub half: bool,
    /// Deflate level for `Zip` and `Zips`, 1 (fastest, the default) to 9 (smallest).
    /// OpenEXR's default is 4; any level decodes the same way.
    pub zip_level: u8,
}

impl Default for ExrOptions {
    fn default() -> Self {
        ExrOptions { compression: ExrCompression::Zip, half: false, zip_level: 1 }
    }
}

impl ExrOptions {
    /// Options with this compression and sample type, and the default deflate level.
    pub fn new(compression: ExrCompression, half: bool) -> Self {
        ExrOptions { compression, half, ..Default::default() }
    }
}

/// OpenEXR's ZIP and ZIPS block coding: the little-endian bytes split into even- and
/// odd-indexed halves, each byte replaced by its difference to the previous one (+128),
/// then zlib-deflated. Returns the raw bytes instead when that is not smaller, as the
/// format allows (a reader tells the two apart by the size).
fn zip_block(le: Vec<u8>, level: u8) -> Vec<u8> {
    let n = le.len();
    let half = n.div_ceil(2);
    let mut packed = vec![0u8; n];
    for (i, &b) in le.iter().enumerate() {
        packed[if i % 2 == 0 { i / 2 } else { half + i / 2 }] = b;
    }
    for i in (1..n).rev() {
        packed[i] = packed[i].wrapping_sub(packed[i - 1]).wrapping_add(128);
    }
    let compressed = miniz_oxide::deflate::compress_to_vec_zlib(&packed, level);
    if compressed.len() < n {
        compressed
    } else {
        le
    }
}

fn exr_text(name: &str) -> Result<Text> {
    if name.is_empty() {
        return Err(Error::invalid("channels", "a channel name is empty"));
    }
    if name.contains('\0') {
        return Err(Error::invalid("channels", format!("channel name {name:?} contains a NUL")));
    }
    let text = Text::new_or_none(name).ok_or_else(|| {
        Error::invalid("channels", format!("channel name {name:?} has characters outside Latin-1"))
    })?;
    if text.bytes().len() > 255 {
        return Err(Error::invalid("channels", format!("channel name {name:?} is longer than 255 bytes")));
    }
    Ok(text)
}

/// Encodes named (H, W) float channels as one single-part scan-line OpenEXR file in memory.
///
/// Channels are stored as float32, or as float16 when `half` (values rounded to nearest,
/// NaN kept NaN, beyond ±65504 become ±inf). The file lists channels in alphabetical order,
/// as the format requires; the order given here does not matter.
pub fn encode_exr(channels: &[(&str, ArrayView2<'_, f32>)], options: ExrOptions) -> Result<Vec<u8>> {
    encode_exr_mixed(channels, &vec![options.half; channels.len()], options)
}

/// Like [`encode_exr`] with the sample type chosen per channel: channel `i` is stored as
/// float16 when `half[i]`, else float32 (`options.half` is not used). The format allows
/// mixed sample types in one part; OpenEXR, OpenCV and [`decode_exr`] read them.
pub fn encode_exr_mixed(channels: &[(&str, ArrayView2<'_, f32>)], half: &[bool], options: ExrOptions) -> Result<Vec<u8>> {
    let planes: Vec<(&str, Plane<'_>)> = channels.iter().map(|(n, v)| (*n, Plane::Single(v.view()))).collect();
    encode_exr_planes(&planes, half, options)
}

/// The samples of one channel: float32, or float16 (a synthesised frame's W and texture).
#[derive(Clone)]
pub enum Plane<'a> {
    Single(ArrayView2<'a, f32>),
    Half(ArrayView2<'a, f16>),
}

impl Plane<'_> {
    fn dim(&self) -> (usize, usize) {
        match self {
            Plane::Single(v) => v.dim(),
            Plane::Half(v) => v.dim(),
        }
    }
}

/// [`encode_exr_mixed`] over float32 or float16 planes. A float16 plane stored as float16
/// is its bits as they are (no rounding: the same file as its float32 widening rounded),
/// stored as float32 it is widened (exactly).
pub fn encode_exr_planes(channels: &[(&str, Plane<'_>)], half: &[bool], options: ExrOptions) -> Result<Vec<u8>> {
    let ExrOptions { compression, zip_level, .. } = options;
    if !(1..=9).contains(&zip_level) {
        return Err(Error::invalid("zip_level", format!("expected 1 to 9, got {zip_level}")));
    }
    if half.len() != channels.len() {
        return Err(Error::invalid("half", format!("expected {} flags (one per channel), got {}", channels.len(), half.len())));
    }
    let first = channels.first().ok_or_else(|| Error::invalid("channels", "need at least one channel"))?;
    let (h, w) = first.1.dim();
    if h == 0 || w == 0 {
        return Err(Error::invalid("channels", format!("image must not be empty, got shape ({h}, {w})")));
    }
    if h > i32::MAX as usize / 2 || w > i32::MAX as usize / 2 {
        return Err(Error::invalid("channels", format!("image of shape ({h}, {w}) is too large for EXR")));
    }
    let mut named = Vec::with_capacity(channels.len());
    for ((name, view), &is_half) in channels.iter().zip(half) {
        if view.dim() != (h, w) {
            return Err(Error::invalid(
                "channels",
                format!("channel {name:?} has shape {:?}, expected ({h}, {w}) like {:?}", view.dim(), first.0),
            ));
        }
        named.push((exr_text(name)?, view.clone(), is_half));
    }
    named.sort_by(|a, b| a.0.bytes().cmp(b.0.bytes()));
    for pair in named.windows(2) {
        if pair[0].0 == pair[1].0 {
            return Err(Error::invalid("channels", format!("channel name {:?} appears twice", pair[0].0.to_string())));
        }
    }

    let descriptions = named
        .iter()
        .map(|(name, _, is_half)| {
            ChannelDescription::new(name.clone(), if *is_half { SampleType::F16 } else { SampleType::F32 }, false)
        })
        .collect();
    let header = Header::new(Text::from(""), Vec2(w, h), descriptions)
        .with_attributes(LayerAttributes::default())
        .with_encoding(compression.to_exr(), BlockDescription::ScanLines, LineOrder::Increasing);

    let lines_per_block = header.compression.scan_lines_per_block();
    let block_starts: Vec<usize> = (0..h).step_by(lines_per_block).collect();
    // Bytes of one pixel row over all channels (each channel's line is w samples).
    let row_bytes: usize = named.iter().map(|(_, _, is_half)| w * if *is_half { 2 } else { 4 }).sum();

    let chunks: Vec<Result<Chunk>> = block_starts
        .par_iter()
        .map(|&y0| {
            let rows = lines_per_block.min(h - y0);
            // Uncompressed blocks are the little-endian bytes themselves, and our own ZIP
            // coder takes those (and lets us pick the level); the exr crate's other coders
            // take native-endian bytes.
            let zip = matches!(compression, ExrCompression::Zip | ExrCompression::Zips);
            let raw = compression == ExrCompression::None;
            let little = zip || raw || cfg!(target_endian = "little");
            let mut data = vec![0u8; rows * row_bytes];
            let mut rest = data.as_mut_slice();
            for y in y0..y0 + rows {
                for (_, view, is_half) in &named {
                    let (line, tail) = rest.split_at_mut(w * if *is_half { 2 } else { 4 });
                    match view {
                        Plane::Single(v) => encode_samples(v.row(y), *is_half, little, line),
                        Plane::Half(v) => encode_half_samples(v.row(y), *is_half, little, line),
                    }
                    rest = tail;
                }
            }
            let compressed = if zip {
                zip_block(data, zip_level)
            } else if raw {
                data
            } else {
                let bounds = exr::meta::attribute::IntegerBounds::new(Vec2(0, y0 as i32), Vec2(w, rows));
                header
                    .compression
                    .compress_image_section_to_le(&header, data, bounds)
                    .map_err(|e| Error::invalid("channels", format!("cannot compress EXR block: {e}")))?
            };
            Ok(Chunk {
                layer_index: 0,
                compressed_block: CompressedBlock::ScanLine(CompressedScanLineBlock {
                    y_coordinate: y0 as i32,
                    compressed_pixels_le: compressed,
                }),
            })
        })
        .collect();

    let payload: usize = chunks
        .iter()
        .map(|c| match c {
            Ok(Chunk { compressed_block: CompressedBlock::ScanLine(b), .. }) => b.compressed_pixels_le.len() + 16,
            _ => 0,
        })
        .sum();
    let mut out = Cursor::new(Vec::with_capacity(payload + 4096));
    exr::block::write(&mut out, Headers::from_vec(vec![header]), true, move |_meta, writer| {
        use exr::block::writer::ChunksWriter;
        for (index, chunk) in chunks.into_iter().enumerate() {
            let chunk = chunk.map_err(|e| exr::error::Error::NotSupported(e.to_string().into()))?;
            writer.write_chunk(index, chunk)?;
        }
        Ok(())
    })
    .map_err(|e| Error::invalid("channels", format!("cannot encode EXR: {e}")))?;
    Ok(out.into_inner())
}

/// Writes named (H, W) float channels to `path` as one OpenEXR file, atomically.
/// See [`encode_exr`].
pub fn write_exr(path: &Path, channels: &[(&str, ArrayView2<'_, f32>)], options: ExrOptions) -> Result<()> {
    let bytes = encode_exr(channels, options)?;
    write_atomic(path, &bytes)
}

/// What an EXR file holds, from its header alone.
#[derive(Clone, Debug, PartialEq)]
pub struct ExrInfo {
    /// (H, W) of the data window.
    pub shape: (usize, usize),
    /// Channel names with their sample type: "half", "float" or "uint".
    pub channels: Vec<(String, &'static str)>,
    /// Compression name, e.g. "zip".
    pub compression: String,
    /// Whether the pixels are stored in tiles rather than scan lines.
    pub tiled: bool,
    /// Number of parts (layers) in the file; only the first is read.
    pub parts: usize,
}

fn sample_type_name(t: SampleType) -> &'static str {
    match t {
        SampleType::F16 => "half",
        SampleType::F32 => "float",
        SampleType::U32 => "uint",
    }
}

fn exr_error(path: &Path, e: exr::error::Error) -> Error {
    match e {
        exr::error::Error::Io(io) if io.kind() == std::io::ErrorKind::UnexpectedEof => {
            Error::format(path, "EXR file is truncated")
        }
        exr::error::Error::Io(io) => Error::format(path, format!("EXR file is corrupt ({io})")),
        exr::error::Error::NotSupported(what) => {
            Error::format(path, format!("EXR feature not supported: {what}"))
        }
        exr::error::Error::Invalid(what) => {
            let lower = what.to_lowercase();
            if lower.contains("eof") || lower.contains("end of file") || lower.contains("unexpected end") {
                Error::format(path, format!("EXR file is truncated ({what})"))
            } else {
                Error::format(path, format!("EXR file is corrupt or truncated ({what})"))
            }
        }
        exr::error::Error::Aborted => Error::format(path, "EXR reading was aborted"),
    }
}

fn exr_reader<'a>(path: &Path, bytes: &'a [u8]) -> Result<exr::block::reader::Reader<Cursor<&'a [u8]>>> {
    if !bytes.starts_with(&EXR_MAGIC) {
        return Err(Error::format(path, format!("not an OpenEXR file: it is {}", what_it_is(bytes))));
    }
    exr::block::read(Cursor::new(bytes), true).map_err(|e| exr_error(path, e))
}

fn header_info(header: &Header, parts: usize) -> ExrInfo {
    ExrInfo {
        shape: (header.layer_size.height(), header.layer_size.width()),
        channels: header
            .channels
            .list
            .iter()
            .map(|c| (c.name.to_string(), sample_type_name(c.sample_type)))
            .collect(),
        compression: compression_name(header.compression),
        tiled: matches!(header.blocks, BlockDescription::Tiles(_)),
        parts,
    }
}

/// Describes an EXR file from its header (`path` is only used in messages).
pub fn decode_exr_info(path: &Path, bytes: &[u8]) -> Result<ExrInfo> {
    let reader = exr_reader(path, bytes)?;
    let headers = reader.headers();
    let first = headers.first().ok_or_else(|| Error::format(path, "EXR file has no parts"))?;
    Ok(header_info(first, headers.len()))
}

/// Reads the header of the EXR file at `path`.
pub fn read_exr_info(path: &Path) -> Result<ExrInfo> {
    decode_exr_info(path, &read_all(path)?)
}

/// Decodes every channel of the first part of an EXR file, at full resolution, as (H, W)
/// float32 (half and uint samples are converted), in the file's (alphabetical) channel
/// order. Scan-line and tiled files with any compression the `exr` crate supports are
/// read; deep data and subsampled channels are refused. `path` is only used in messages.
pub fn decode_exr(path: &Path, bytes: &[u8]) -> Result<Vec<(String, Array2<f32>)>> {
    let reader = exr_reader(path, bytes)?;
    let header = reader.headers().first().ok_or_else(|| Error::format(path, "EXR file has no parts"))?.clone();
    if header.deep {
        return Err(Error::format(path, "deep EXR data is not supported"));
    }
    if let Some(c) = header.channels.list.iter().find(|c| c.sampling != Vec2(1, 1)) {
        return Err(Error::format(path, format!("channel {:?} is subsampled, which is not supported", c.name.to_string())));
    }
    let (w, h) = (header.layer_size.width(), header.layer_size.height());
    let n_channels = header.channels.list.len();
    if w.checked_mul(h).and_then(|a| a.checked_mul(n_channels.max(1))).is_none_or(|n| n > MAX_SAMPLES) {
        return Err(Error::format(path, format!("EXR header claims an implausible size {w} x {h} x {n_channels}")));
    }

    let chunks = reader
        .filter_chunks(false, |_, _, block| block.layer == 0 && block.level == Vec2(0, 0))
        .map_err(|e| exr_error(path, e))?;
    let meta = exr::block::reader::ChunksReader::meta_data(&chunks).clone();
    let expected = exr::block::reader::ChunksReader::expected_chunk_count(&chunks);
    let mut raw = Vec::with_capacity(expected);
    for chunk in chunks {
        raw.push(chunk.map_err(|e| exr_error(path, e))?);
    }
    let blocks: Vec<UncompressedBlock> = raw
        .into_par_iter()
        .map(|chunk| UncompressedBlock::decompress_chunk(chunk, &meta, true).map_err(|e| exr_error(path, e)))
        .collect::<Result<_>>()?;

    // Every pixel must be covered once; a file whose offset table skips blocks is corrupt.
    let covered: usize = blocks.iter().map(|b| b.index.pixel_size.area()).sum();
    if covered != w * h {
        return Err(Error::format(path, format!("EXR blocks cover {covered} of {} pixels", w * h)));
    }

    let mut planes: Vec<Array2<f32>> = (0..n_channels).map(|_| Array2::<f32>::zeros((h, w))).collect();
    let list = &header.channels.list;
    planes.par_iter_mut().enumerate().try_for_each(|(c, plane)| -> Result<()> {
        let sample_type = list[c].sample_type;
        for block in &blocks {
            for line in block.lines(&header.channels) {
                if line.location.channel != c {
                    continue;
                }
                let Vec2(x0, y) = line.location.position;
                let n = line.location.sample_count;
                if y >= h || x0 + n > w {
                    return Err(Error::format(path, "EXR block lies outside the data window"));
                }
                let mut row = plane.row_mut(y);
                let dst = &mut row.as_slice_mut().expect("rows of a fresh array are contiguous")[x0..x0 + n];
                decode_samples(line.value, sample_type, dst);
            }
        }
        Ok(())
    })?;
    Ok(list.iter().map(|c| c.name.to_string()).zip(planes).collect())
}

fn encode_samples(row: ndarray::ArrayView1<'_, f32>, half: bool, little: bool, dst: &mut [u8]) {
    if half {
        for (d, &v) in dst.chunks_exact_mut(2).zip(row.iter()) {
            let h = f16::from_f32(v);
            d.copy_from_slice(&if little { h.to_le_bytes() } else { h.to_ne_bytes() });
        }
    } else {
        for (d, &v) in dst.chunks_exact_mut(4).zip(row.iter()) {
            d.copy_from_slice(&if little { v.to_le_bytes() } else { v.to_ne_bytes() });
        }
    }
}

fn encode_half_samples(row: ndarray::ArrayView1<'_, f16>, half: bool, little: bool, dst: &mut [u8]) {
    if half {
        for (d, &h) in dst.chunks_exact_mut(2).zip(row.iter()) {
            d.copy_from_slice(&if little { h.to_le_bytes() } else { h.to_ne_bytes() });
        }
    } else {
        for (d, &h) in dst.chunks_exact_mut(4).zip(row.iter()) {
            let v = h.to_f32();
            d.copy_from_slice(&if little { v.to_le_bytes() } else { v.to_ne_bytes() });
        }
    }
}

fn decode_samples(bytes: &[u8], sample_type: SampleType, dst: &mut [f32]) {
    match sample_type {
        SampleType::F32 => {
            for (d, b) in dst.iter_mut().zip(bytes.chunks_exact(4)) {
                *d = f32::from_ne_bytes([b[0], b[1], b[2], b[3]]);
            }
        }
        SampleType::F16 => {
            for (d, b) in dst.iter_mut().zip(bytes.chunks_exact(2)) {
                *d = f16::from_ne_bytes([b[0], b[1]]).to_f32();
            }
        }
        SampleType::U32 => {
            for (d, b) in dst.iter_mut().zip(bytes.chunks_exact(4)) {
                *d = u32::from_ne_bytes([b[0], b[1], b[2], b[3]]) as f32;
            }
        }
    }
}

/// Reads the EXR file at `path`; see [`decode_exr`].
pub fn read_exr(path: &Path) -> Result<Vec<(String, Array2<f32>)>> {
    decode_exr(path, &read_all(path)?)
}

// ---------------------------------------------------------------------------------------
// PNG

/// Pixels of a PNG image: (H, W, C) with C = 1 (grey), 2 (grey + alpha), 3 (RGB) or
/// 4 (RGBA), 8 or 16 bits per sample.
#[derive(Clone, Debug, PartialEq)]
pub enum PngPixels {
    U8(Array3<u8>),
    U16(Array3<u16>),
}

fn png_color(channels: usize, sixteen: bool) -> Result<image::ExtendedColorType> {
    use image::ExtendedColorType as C;
    Ok(match (channels, sixteen) {
        (1, false) => C::L8,
        (2, false) => C::La8,
        (3, false) => C::Rgb8,
        (4, false) => C::Rgba8,
        (1, true) => C::L16,
        (2, true) => C::La16,
        (3, true) => C::Rgb16,
        (4, true) => C::Rgba16,
        _ => {
            return Err(Error::invalid(
                "image",
                format!("expected 1, 2, 3 or 4 channels (grey, grey+alpha, RGB, RGBA), got {channels}"),
            ))
        }
    })
}

fn check_png_size(h: usize, w: usize) -> Result<()> {
    if h == 0 || w == 0 || h > u32::MAX as usize || w > u32::MAX as usize {
        return Err(Error::invalid("image", format!("expected a non-empty image, got shape ({h}, {w})")));
    }
    Ok(())
}

fn encode_png_bytes(data: &[u8], h: usize, w: usize, color: image::ExtendedColorType) -> Result<Vec<u8>> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    use image::ImageEncoder;
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Adaptive)
        .write_image(data, w as u32, h as u32, color)
        .map_err(|e| Error::invalid("image", format!("cannot encode PNG: {e}")))?;
    Ok(out)
}

/// Encodes 8-bit pixels (H, W, C), C in 1..=4, as PNG.
pub fn encode_png_u8(image: ArrayView3<'_, u8>) -> Result<Vec<u8>> {
    let (h, w, c) = image.dim();
    check_png_size(h, w)?;
    let color = png_color(c, false)?;
    let data: Vec<u8> = image.iter().copied().collect();
    encode_png_bytes(&data, h, w, color)
}

/// Encodes 16-bit pixels (H, W, C), C in 1..=4, as PNG.
pub fn encode_png_u16(image: ArrayView3<'_, u16>) -> Result<Vec<u8>> {
    let (h, w, c) = image.dim();
    check_png_size(h, w)?;
    let color = png_color(c, true)?;
    let data: Vec<u8> = image.iter().flat_map(|v| v.to_ne_bytes()).collect();
    encode_png_bytes(&data, h, w, color)
}

/// Writes pixels to `path` as PNG, atomically.
pub fn write_png(path: &Path, image: &PngPixels) -> Result<()> {
    let bytes = match image {
        PngPixels::U8(a) => encode_png_u8(a.view())?,
        PngPixels::U16(a) => encode_png_u16(a.view())?,
    };
    write_atomic(path, &bytes)
}

/// Decodes a PNG file (`path` is only used in messages). Palette and 1/2/4-bit images are
/// expanded to 8 bits; 16-bit samples stay 16-bit.
pub fn decode_png(path: &Path, bytes: &[u8]) -> Result<PngPixels> {
    use image::codecs::png::PngDecoder;
    use image::{ColorType, ImageDecoder};
    if !bytes.starts_with(&PNG_MAGIC) {
        return Err(Error::format(path, format!("not a PNG file: it is {}", what_it_is(bytes))));
    }
    let corrupt = |e: image::ImageError| {
        let text = e.to_string();
        if text.to_lowercase().contains("eof") || text.to_lowercase().contains("end of") {
            Error::format(path, format!("PNG file is truncated ({text})"))
        } else {
            Error::format(path, format!("PNG file is corrupt ({text})"))
        }
    };
    let decoder = PngDecoder::new(Cursor::new(bytes)).map_err(corrupt)?;
    let (w, h) = decoder.dimensions();
    let (w, h) = (w as usize, h as usize);
    let color = decoder.color_type();
    let channels = color.channel_count() as usize;
    if w.checked_mul(h).and_then(|a| a.checked_mul(channels)).is_none_or(|n| n > MAX_SAMPLES) {
        return Err(Error::format(path, format!("PNG header claims an implausible size {w} x {h}")));
    }
    let mut buf = vec![0u8; decoder.total_bytes() as usize];
    decoder.read_image(&mut buf).map_err(corrupt)?;
    Ok(match color {
        ColorType::L8 | ColorType::La8 | ColorType::Rgb8 | ColorType::Rgba8 => {
            PngPixels::U8(Array3::from_shape_vec((h, w, channels), buf).expect("decoder gave h * w * c bytes"))
        }
        ColorType::L16 | ColorType::La16 | ColorType::Rgb16 | ColorType::Rgba16 => {
            let samples: Vec<u16> = buf.chunks_exact(2).map(|b| u16::from_ne_bytes([b[0], b[1]])).collect();
            PngPixels::U16(Array3::from_shape_vec((h, w, channels), samples).expect("decoder gave h * w * c samples"))
        }
        other => return Err(Error::format(path, format!("unsupported PNG colour type {other:?}"))),
    })
}

/// Reads the PNG file at `path`; see [`decode_png`].
pub fn read_png(path: &Path) -> Result<PngPixels> {
    decode_png(path, &read_all(path)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array2;

    fn plane(h: usize, w: usize, seed: u32) -> Array2<f32> {
        let mut state = seed.wrapping_mul(2654435761).wrapping_add(1);
        Array2::from_shape_fn((h, w), |_| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            (state as f32 / u32::MAX as f32) * 200.0 - 100.0
        })
    }

    fn temp_dir(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("facesynth-io-{tag}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn exr_round_trip_is_bitwise_for_every_compression() {
        for compression in [ExrCompression::None, ExrCompression::Rle, ExrCompression::Zips, ExrCompression::Zip, ExrCompression::Piz] {
            for (h, w) in [(1, 1), (17, 5), (33, 64), (40, 31)] {
                let mut d = plane(h, w, 1);
                d[[0, 0]] = f32::NAN;
                let r = plane(h, w, 2);
                let named = [("R", r.view()), ("D", d.view())];
                let bytes = encode_exr(&named, ExrOptions::new(compression, false)).unwrap();
                let back = decode_exr(Path::new("x.exr"), &bytes).unwrap();
                let names: Vec<&str> = back.iter().map(|(n, _)| n.as_str()).collect();
                assert_eq!(names, ["D", "R"]);
                let bits = |a: &Array2<f32>| a.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&back[0].1), bits(&d), "{compression:?} {h}x{w}");
                assert_eq!(bits(&back[1].1), bits(&r), "{compression:?} {h}x{w}");
            }
        }
    }

    #[test]
    fn every_zip_level_decodes_to_the_same_values() {
        let mut d = plane(37, 29, 9);
        d.slice_mut(ndarray::s![5..20, 3..9]).fill(f32::NAN);
        let mut sizes = Vec::new();
        for zip_level in 1..=9 {
            for compression in [ExrCompression::Zip, ExrCompression::Zips] {
                let options = ExrOptions { compression, half: false, zip_level };
                let bytes = encode_exr(&[("D", d.view())], options).unwrap();
                let back = decode_exr(Path::new("x.exr"), &bytes).unwrap();
                assert!(back[0].1.iter().zip(d.iter()).all(|(a, b)| a.to_bits() == b.to_bits()));
                sizes.push(bytes.len());
            }
        }
        assert!(sizes[0] >= sizes[sizes.len() - 2], "level 9 no larger than level 1");
    }

    #[test]
    fn half_rounds_to_nearest_and_keeps_nan() {
        let mut d = plane(9, 7, 3);
        d[[2, 3]] = f32::NAN;
        d[[4, 4]] = 1e6;
        let bytes = encode_exr(&[("D", d.view())], ExrOptions::new(ExrCompression::Zip, true)).unwrap();
        let info = decode_exr_info(Path::new("x.exr"), &bytes).unwrap();
        assert_eq!(info.channels, vec![("D".to_string(), "half")]);
        let back = decode_exr(Path::new("x.exr"), &bytes).unwrap();
        for (a, b) in back[0].1.iter().zip(d.iter()) {
            assert_eq!(a.to_bits(), f16::from_f32(*b).to_f32().to_bits());
        }
        assert!(back[0].1[[2, 3]].is_nan());
        assert!(back[0].1[[4, 4]].is_infinite());
    }

    #[test]
    fn half_planes_are_the_rounded_float_planes() {
        let mut d = plane(19, 13, 4);
        d[[3, 2]] = f32::NAN;
        d[[1, 1]] = -0.0;
        d[[2, 5]] = 1e-6;
        let r = plane(19, 13, 5).mapv(|v| v / 200.0 + 0.5);
        let (d16, r16) = (d.mapv(f16::from_f32), r.mapv(f16::from_f32));
        for compression in [ExrCompression::None, ExrCompression::Zip, ExrCompression::Piz, ExrCompression::Rle] {
            let options = ExrOptions::new(compression, false);
            let want = encode_exr_mixed(&[("R", r.view()), ("D", d.view())], &[true, true], options).unwrap();
            let got = encode_exr_planes(&[("R", Plane::Half(r16.view())), ("D", Plane::Half(d16.view()))], &[true, true], options).unwrap();
            assert_eq!(want, got, "{compression:?}");
            // A float16 plane stored as float32 is widened.
            let wide = encode_exr_planes(&[("D", Plane::Half(d16.view()))], &[false], options).unwrap();
            assert_eq!(decode_exr_info(Path::new("x.exr"), &wide).unwrap().channels, vec![("D".to_string(), "float")]);
            let back = decode_exr(Path::new("x.exr"), &wide).unwrap();
            assert!(back[0].1.iter().zip(d16.iter()).all(|(a, b)| a.to_bits() == b.to_f32().to_bits() || (a.is_nan() && b.is_nan())));
        }
    }

    #[test]
    fn mixed_sample_types_round_trip_per_channel() {
        let mut d = plane(19, 13, 4);
        d[[3, 2]] = f32::NAN;
        let r = plane(19, 13, 5).mapv(|v| v / 200.0 + 0.5);
        for compression in [ExrCompression::None, ExrCompression::Zip, ExrCompression::Piz, ExrCompression::Rle] {
            let bytes = encode_exr_mixed(&[("R", r.view()), ("D", d.view())], &[true, false], ExrOptions::new(compression, false)).unwrap();
            let info = decode_exr_info(Path::new("x.exr"), &bytes).unwrap();
            assert_eq!(info.channels, vec![("D".to_string(), "float"), ("R".to_string(), "half")]);
            let back = decode_exr(Path::new("x.exr"), &bytes).unwrap();
            assert!(back[0].1.iter().zip(d.iter()).all(|(a, b)| a.to_bits() == b.to_bits()), "{compression:?}");
            for (a, b) in back[1].1.iter().zip(r.iter()) {
                assert_eq!(a.to_bits(), f16::from_f32(*b).to_f32().to_bits(), "{compression:?}");
            }
        }
        assert!(encode_exr_mixed(&[("D", d.view())], &[true, false], ExrOptions::default()).is_err());
    }

    #[test]
    fn bad_channels_are_refused() {
        let a = plane(4, 4, 1);
        let b = plane(4, 5, 1);
        assert!(encode_exr(&[], ExrOptions::new(ExrCompression::Zip, false)).is_err());
        assert!(encode_exr(&[("A", a.view()), ("B", b.view())], ExrOptions::new(ExrCompression::Zip, false)).is_err());
        assert!(encode_exr(&[("A", a.view()), ("A", a.view())], ExrOptions::new(ExrCompression::Zip, false)).is_err());
        assert!(encode_exr(&[("", a.view())], ExrOptions::new(ExrCompression::Zip, false)).is_err());
        assert!(ExrCompression::parse("b44").is_err());
        let bad_level = ExrOptions { zip_level: 0, ..Default::default() };
        assert!(encode_exr(&[("A", a.view())], bad_level).is_err());
    }

    #[test]
    fn damaged_files_are_format_errors() {
        let d = plane(64, 64, 5);
        let bytes = encode_exr(&[("D", d.view()), ("W", d.view())], ExrOptions::new(ExrCompression::Zip, false)).unwrap();
        let p = Path::new("frame.exr");
        for cut in [0, 3, 20, 200, bytes.len() / 2, bytes.len() - 1] {
            let err = decode_exr(p, &bytes[..cut]).unwrap_err();
            assert!(matches!(err, Error::Format { .. }), "cut at {cut}: {err}");
        }
        let png = encode_png_u8(Array3::<u8>::zeros((2, 2, 3)).view()).unwrap();
        let err = decode_exr(p, &png).unwrap_err();
        assert!(err.to_string().contains("PNG"), "{err}");
        let mut flipped = bytes.clone();
        let n = flipped.len();
        for b in &mut flipped[n - 400..n - 200] {
            *b ^= 0x5a;
        }
        assert!(matches!(decode_exr(p, &flipped), Err(Error::Format { .. })));
    }

    #[test]
    fn atomic_write_replaces_and_leaves_no_temporary() {
        let dir = temp_dir("atomic");
        let path = dir.join("a.exr");
        let d = plane(8, 8, 1);
        write_exr(&path, &[("D", d.view())], ExrOptions::new(ExrCompression::Zip, false)).unwrap();
        write_exr(&path, &[("D", d.view()), ("W", d.view())], ExrOptions::new(ExrCompression::Piz, false)).unwrap();
        assert_eq!(read_exr(&path).unwrap().len(), 2);
        assert_eq!(fs::read_dir(&dir).unwrap().count(), 1);
        let missing = dir.join("no/such/folder/a.exr");
        assert!(matches!(write_exr(&missing, &[("D", d.view())], ExrOptions::new(ExrCompression::Zip, false)), Err(Error::Io { .. })));
        assert!(matches!(read_exr(&dir.join("absent.exr")), Err(Error::Io { .. })));
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn png_round_trip_8_and_16_bit() {
        for c in 1..=4 {
            let a = Array3::from_shape_fn((5, 7, c), |(y, x, k)| (y * 31 + x * 7 + k * 60) as u8);
            let bytes = encode_png_u8(a.view()).unwrap();
            assert_eq!(decode_png(Path::new("a.png"), &bytes).unwrap(), PngPixels::U8(a));
            let b = Array3::from_shape_fn((5, 7, c), |(y, x, k)| (y * 9000 + x * 300 + k * 7) as u16);
            let bytes = encode_png_u16(b.view()).unwrap();
            assert_eq!(decode_png(Path::new("a.png"), &bytes).unwrap(), PngPixels::U16(b));
        }
        assert!(encode_png_u8(Array3::<u8>::zeros((2, 2, 5)).view()).is_err());
        let bytes = encode_png_u8(Array3::<u8>::zeros((20, 20, 3)).view()).unwrap();
        assert!(matches!(decode_png(Path::new("a.png"), &bytes[..bytes.len() - 20]), Err(Error::Format { .. })));
        assert!(matches!(decode_png(Path::new("a.png"), b"GIF89a"), Err(Error::Format { .. })));
    }
}

