//! Base-colour textures: decoding PNG/JPEG files with bounded memory.

use super::SceneError;
use image::{ImageReader, Limits, RgbaImage};
use std::path::{Path, PathBuf};

/// The largest texture side accepted, in pixels.
pub const MAX_TEXTURE_SIDE: u32 = 8192;

/// A decoded sRGB-encoded RGBA8 texture.
#[derive(Debug, Clone, PartialEq)]
pub struct Texture {
    /// Where it came from (a file, or `file.gltf#image3` for embedded images).
    pub path: PathBuf,
    /// The pixels, sRGB-encoded, straight alpha.
    pub image: RgbaImage,
}

/// Decodes an image file with memory limits; errors name the file.
pub fn load(path: &Path) -> Result<Texture, SceneError> {
    let reader = ImageReader::open(path)
        .map_err(|e| SceneError::file(path, format!("cannot open texture: {e}")))?
        .with_guessed_format()
        .map_err(|e| SceneError::file(path, format!("cannot read texture: {e}")))?;
    decode(path, reader)
}

/// Decodes an in-memory encoded image (e.g. embedded in a .glb) with the same limits.
pub fn load_bytes(name: &Path, bytes: &[u8]) -> Result<Texture, SceneError> {
    let reader = ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| SceneError::file(name, format!("cannot read texture: {e}")))?;
    decode(name, reader)
}

fn decode<R: std::io::BufRead + std::io::Seek>(path: &Path, mut reader: ImageReader<R>) -> Result<Texture, SceneError> {
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_TEXTURE_SIDE);
    limits.max_image_height = Some(MAX_TEXTURE_SIDE);
    limits.max_alloc = Some(512 << 20);
    reader.limits(limits);
    let image = reader
        .decode()
        .map_err(|e| SceneError::file(path, format!("not a readable PNG/JPEG texture ({e})")))?
        .to_rgba8();
    Ok(Texture { path: path.to_path_buf(), image })
}
