//! File helpers shared by the readers and writers: every failure becomes a
//! [`BopError`] naming the path.

use std::fmt::Display;
use std::io::Write;
use std::path::Path;

use image::codecs::png::PngEncoder;
use image::{DynamicImage, ExtendedColorType, ImageEncoder};
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::error::BopError;

/// Reads a whole file; a missing one is [`BopError::Missing`] with `what`.
pub(crate) fn read_bytes(path: &Path, what: &str) -> Result<Vec<u8>, BopError> {
    std::fs::read(path).map_err(|source| {
        if source.kind() == std::io::ErrorKind::NotFound {
            BopError::Missing { path: path.to_owned(), what: what.to_owned() }
        } else {
            BopError::Read { path: path.to_owned(), source }
        }
    })
}

/// Reads and parses a JSON file; `what` names it in messages.
pub(crate) fn read_json<T: DeserializeOwned>(path: &Path, what: &'static str) -> Result<T, BopError> {
    let bytes = read_bytes(path, what)?;
    serde_json::from_slice(&bytes).map_err(|source| BopError::Json { path: path.to_owned(), what, source })
}

/// A JSON object with one compact line per key, in the order given, as
/// bop_toolkit writes its scene files: diffable and still small.
pub(crate) fn json_lines<K: Display, V: Serialize>(
    path: &Path,
    entries: impl IntoIterator<Item = (K, V)>,
) -> Result<Vec<u8>, BopError> {
    let mut out = b"{".to_vec();
    let mut first = true;
    for (k, v) in entries {
        let value = serde_json::to_string(&v).map_err(|e| BopError::Write {
            path: path.to_owned(),
            source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
        })?;
        out.extend_from_slice(if first { b"\n  \"" } else { b",\n  \"" });
        out.extend_from_slice(format!("{k}\": {value}").as_bytes());
        first = false;
    }
    out.extend_from_slice(b"\n}\n");
    Ok(out)
}

/// Writes durably: temp file, fsync, rename, directory fsync (a crash
/// leaves the old file or the new one, never a torn one).
pub(crate) fn write_durable(path: &Path, bytes: &[u8]) -> Result<(), BopError> {
    zerobp_cad::store::write_atomic(path, bytes).map_err(|source| BopError::Write { path: path.to_owned(), source })
}

/// Writes to a temp file and renames it into place, without fsync: a
/// reader never sees a half-written file under its final name. For the
/// many images of a scene, whose index (the scene JSON) is written durably
/// last.
pub(crate) fn write_replace(path: &Path, bytes: &[u8]) -> Result<(), BopError> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("file");
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        drop(f);
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(|source| BopError::Write { path: path.to_owned(), source })
}

pub(crate) fn create_dir(path: &Path) -> Result<(), BopError> {
    std::fs::create_dir_all(path).map_err(|source| BopError::Write { path: path.to_owned(), source })
}

/// Encodes a 16-bit grayscale PNG; `pixels`: width×height, row-major.
pub(crate) fn encode_png_gray16(path: &Path, width: u32, height: u32, pixels: &[u16]) -> Result<Vec<u8>, BopError> {
    // The encoder takes native-endian samples and writes PNG's big-endian.
    let bytes: Vec<u8> = pixels.iter().flat_map(|v| v.to_ne_bytes()).collect();
    encode_png(path, width, height, &bytes, ExtendedColorType::L16)
}

/// Encodes an 8-bit grayscale PNG; `pixels`: width×height, row-major.
pub(crate) fn encode_png_gray8(path: &Path, width: u32, height: u32, pixels: &[u8]) -> Result<Vec<u8>, BopError> {
    encode_png(path, width, height, pixels, ExtendedColorType::L8)
}

fn encode_png(
    path: &Path,
    width: u32,
    height: u32,
    bytes: &[u8],
    color: ExtendedColorType,
) -> Result<Vec<u8>, BopError> {
    let mut out = Vec::new();
    PngEncoder::new(&mut out).write_image(bytes, width, height, color).map_err(|e| BopError::Write {
        path: path.to_owned(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
    })?;
    Ok(out)
}

/// Decodes a PNG file (by content, whatever its extension says).
pub(crate) fn read_png(path: &Path, what: &str) -> Result<DynamicImage, BopError> {
    let bytes = read_bytes(path, what)?;
    image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
        .map_err(|e| BopError::Png { path: path.to_owned(), detail: e.to_string() })
}

/// A description of a decoded image's pixel format for messages.
pub(crate) fn describe(img: &DynamicImage) -> String {
    let c = img.color();
    let kind = if c.has_color() { "colour" } else { "gray" };
    let alpha = if c.has_alpha() { " with alpha" } else { "" };
    format!("a {}-bit {kind}{alpha} image", c.bits_per_pixel() / u16::from(c.channel_count()))
}
