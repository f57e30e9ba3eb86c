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

    /// Writes every output it holds as `<stem>.png`, `<stem>.depth.exr`,
    /// `<stem>.normals.png`, `<stem>.semantic.png`, `<stem>.instance.png` and
    /// `<stem>.camera.json`; returns the paths written.
    pub fn write_all(&self, stem: &Path) -> std::io::Result<Vec<PathBuf>> {
        let with = |suffix: &str| PathBuf::from(format!("{}{suffix}", stem.display()));
        let mut written = Vec::new();
        let rgb = with(".png");
        write_png(&rgb, self.width, self.height, image::ColorType::Rgb8, &self.rgb)?;
        written.push(rgb);
        if let Some(depth) = &self.depth {
            let p = with(".depth.exr");
            write_depth_exr(&p, self.width, self.height, depth)?;
            written.push(p);
        }
        if let Some(n) = &self.normals {
            let p = with(".normals.png");
            write_png(&p, self.width, self.height, image::ColorType::Rgb8, n)?;
            written.push(p);
        }
        for (suffix, ids) in [(".semantic.png", &self.semantic), (".instance.png", &self.instance)] {
            if let Some(ids) = ids {
                let p = with(suffix);
                write_png(&p, self.width, self.height, image::ColorType::L16, bytemuck::cast_slice(ids))?;
                written.push(p);
            }
        }
        let p = with(".camera.json");
        let json = serde_json::to_vec_pretty(&self.camera).map_err(std::io::Error::other)?;
        write_atomic(&p, |f| f.write_all(&json))?;
        written.push(p);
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

/// Encodes and atomically writes a PNG. 16-bit samples are given in native byte order.
pub fn write_png(path: &Path, width: u32, height: u32, color: image::ColorType, data: &[u8]) -> std::io::Result<()> {
    use image::ImageEncoder;
    write_atomic(path, |f| {
        let buf = std::io::BufWriter::new(f);
        let encoder = image::codecs::png::PngEncoder::new_with_quality(buf, image::codecs::png::CompressionType::Fast, image::codecs::png::FilterType::Adaptive);
        encoder.write_image(data, width, height, color.into()).map_err(std::io::Error::other)
    })
}

/// Atomically writes a single-channel (`Z`) 32-bit float EXR.
pub fn write_depth_exr(path: &Path, width: u32, height: u32, depth: &[f32]) -> std::io::Result<()> {
    use exr::prelude::*;
    let channel = AnyChannel::new("Z", FlatSamples::F32(depth.to_vec()));
    let layer = Layer::new((width as usize, height as usize), LayerAttributes::named("depth"), Encoding::FAST_LOSSLESS, AnyChannels::sort(vec![channel].into()));
    let image = Image::from_layer(layer);
    // Non-parallel: parallel compression writes chunks in completion order, so the same
    // depth map would give different bytes from run to run.
    write_atomic(path, |f| image.write().non_parallel().to_buffered(std::io::BufWriter::new(f)).map_err(std::io::Error::other))
}

/// Reads a depth EXR written by [`write_depth_exr`]: (width, height, values).
pub fn read_depth_exr(path: &Path) -> Result<(u32, u32, Vec<f32>), String> {
    use exr::prelude::*;
    let image = read_all_flat_layers_from_file(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let layer = image.layer_data.first().ok_or_else(|| format!("{}: no layer", path.display()))?;
    let channel = layer.channel_data.list.iter().find(|c| c.name == Text::from("Z")).ok_or_else(|| format!("{}: no Z channel", path.display()))?;
    let values: Vec<f32> = channel.sample_data.values_as_f32().collect();
    Ok((layer.size.width() as u32, layer.size.height() as u32, values))
}
