//! What one rendered view produces, and how it is written to disk.
//!
//! Files: RGB as 8-bit sRGB PNG; depth as a single-channel 32-bit float OpenEXR (channel
//! `Z`, camera-space z in metres, positive in front of the camera, +∞ where nothing was
//! hit); normals as RGB PNG encoding camera-space unit normals as (n + 1) / 2 (glTF camera
//! axes: +X right, +Y up, +Z towards the viewer); semantic and instance ids as 16-bit
//! grey PNGs; the camera as JSON. Every file is written to a temporary name in the same
//! folder and renamed, so a killed run never leaves a half-written file under the real name.

use crate::scene::{Intrinsics, Pose};
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Which outputs to read back besides RGB.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct Outputs {
    /// Camera-space depth.
    pub depth: bool,
    /// Camera-space normals.
    pub normals: bool,
    /// Semantic and instance ids.
    pub ids: bool,
}

impl Outputs {
    /// RGB only.
    pub const RGB: Outputs = Outputs { depth: false, normals: false, ids: false };
    /// Everything.
    pub const ALL: Outputs = Outputs { depth: true, normals: true, ids: true };
}

/// One rendered view.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// RGB8, sRGB-encoded, row-major from the top-left.
    pub rgb: Vec<u8>,
    /// Camera-space z (m), +∞ for background; when asked for.
    pub depth: Option<Vec<f32>>,
    /// Camera-space normals encoded as RGB8 (n + 1) / 2; when asked for.
    pub normals: Option<Vec<u8>>,
    /// Semantic class id per pixel (0 = background); when asked for.
    pub semantic: Option<Vec<u16>>,
    /// Instance id per pixel (0 = background); when asked for.
    pub instance: Option<Vec<u16>>,
    /// The camera that took it.
    pub camera: CameraRecord,
}

/// The camera of a frame as written to JSON.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraRecord {
    /// Lens and image size.
    pub intrinsics: Intrinsics,
    /// OpenCV-style K (x right, y down, z forward), row-major.
    pub k: [[f32; 3]; 3],
    /// World-from-camera 4×4, row-major, glTF camera axes (looks down −Z, +Y up).
    pub world_from_camera: [[f32; 4]; 4],
    /// The pose as position + quaternion (x, y, z, w).
    pub pose: Pose,
    /// What the depth file holds.
    pub depth_convention: &'static str,
}

impl CameraRecord {
    /// The record for a camera at `pose` with `intrinsics`.
    pub fn new(intrinsics: Intrinsics, pose: Pose) -> Self {
        let m = pose.world_from_camera().transpose().to_cols_array_2d();
        CameraRecord { intrinsics, k: intrinsics.k_matrix(), world_from_camera: m, pose, depth_convention: "camera-space z in metres, positive in front of the camera, +inf where nothing was hit" }
    }
}

impl Frame {
    /// The RGB value at pixel (x, y).
    pub fn rgb_at(&self, x: u32, y: u32) -> [u8; 3] {
        let i = ((y * self.width + x) * 3) as usize;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    /// Encodes every output this frame holds, as (file suffix, bytes): `png` (RGB),
    /// `depth.exr`, `normals.png`, `semantic.png`, `instance.png` and `camera.json`.
    /// Encoding is deterministic: the same frame always gives the same bytes.
    pub fn encode(&self) -> std::io::Result<Vec<(&'static str, Vec<u8>)>> {
        let mut out = vec![("png", encode_png(self.width, self.height, image::ColorType::Rgb8, &self.rgb)?)];
        if let Some(depth) = &self.depth {
            out.push(("depth.exr", encode_depth_exr(self.width, self.height, depth)?));
        }
        if let Some(n) = &self.normals {
            out.push(("normals.png", encode_png(self.width, self.height, image::ColorType::Rgb8, n)?));
        }
        for (suffix, ids) in [("semantic.png", &self.semantic), ("instance.png", &self.instance)] {
            if let Some(ids) = ids {
                out.push((suffix, encode_png(self.width, self.height, image::ColorType::L16, bytemuck::cast_slice(ids))?));
            }
        }
        out.push(("camera.json", serde_json::to_vec_pretty(&self.camera).map_err(std::io::Error::other)?));
        Ok(out)
    }

    /// Writes every output beside `stem` (`stem.png`, `stem.depth.exr`, ...), each
    /// atomically, and returns the paths written.
    pub fn write_all(&self, stem: &Path) -> std::io::Result<Vec<PathBuf>> {
        let mut written = Vec::new();
        for (suffix, bytes) in self.encode()? {
            let path = PathBuf::from(format!("{}.{suffix}", stem.display()));
            write_atomic(&path, |f| f.write_all(&bytes))?;
            written.push(path);
        }
        Ok(written)
    }
}


/// Writes a file through `write` to a temporary sibling, syncs it and renames it into place.
pub fn write_atomic(path: &Path, write: impl FnOnce(&mut std::fs::File) -> std::io::Result<()>) -> std::io::Result<()> {
    let name = path.file_name().ok_or_else(|| std::io::Error::other(format!("{} is not a file path", path.display())))?;
    let tmp = path.with_file_name(format!(".{}.tmp", name.to_string_lossy()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        write(&mut f)?;
        f.sync_data()
    })();
    match result {
        Ok(()) => std::fs::rename(&tmp, path),
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(std::io::Error::new(e.kind(), format!("cannot write {}: {e}", path.display())))
        }
    }
}

/// Encodes 8-bit RGB or 16-bit grey pixels as PNG (fast compression, adaptive filter).
pub fn encode_png(width: u32, height: u32, color: image::ColorType, data: &[u8]) -> std::io::Result<Vec<u8>> {
    use image::ImageEncoder;
    let mut buf = Vec::new();
    let encoder = image::codecs::png::PngEncoder::new_with_quality(&mut buf, image::codecs::png::CompressionType::Fast, image::codecs::png::FilterType::Adaptive);
    encoder.write_image(data, width, height, color.into()).map_err(std::io::Error::other)?;
    Ok(buf)
}

/// Encodes a depth map as a single-channel (`Z`) 32-bit float OpenEXR.
pub fn encode_depth_exr(width: u32, height: u32, depth: &[f32]) -> std::io::Result<Vec<u8>> {
    use exr::prelude::*;
    let channel = AnyChannel::new("Z", FlatSamples::F32(depth.to_vec()));
    let layer = Layer::new((width as usize, height as usize), LayerAttributes::named("depth"), Encoding::FAST_LOSSLESS, AnyChannels::sort(vec![channel].into()));
    let image = Image::from_layer(layer);
    let mut buf = std::io::Cursor::new(Vec::new());
    // Non-parallel: parallel compression writes chunks in completion order, so the same
    // depth map would give different bytes from run to run.
    image.write().non_parallel().to_buffered(&mut buf).map_err(std::io::Error::other)?;
    Ok(buf.into_inner())
}

/// Reads a depth EXR written by [`encode_depth_exr`]: (width, height, values).
pub fn read_depth_exr(path: &Path) -> Result<(u32, u32, Vec<f32>), String> {
    use exr::prelude::*;
    let image = read_all_flat_layers_from_file(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let layer = image.layer_data.first().ok_or_else(|| format!("{}: no layer", path.display()))?;
    let channel = layer.channel_data.list.iter().find(|c| c.name.eq("Z")).ok_or_else(|| format!("{}: no Z channel", path.display()))?;
    let values: Vec<f32> = channel.sample_data.values_as_f32().collect();
    Ok((layer.size.width() as u32, layer.size.height() as u32, values))
}
