//! The procedural generator of the textures shipped in `textures/`: seamless, seeded,
//! made here so that every asset of the project is reproducible from source.
//! `simgap textures --out textures/` rewrites them; a test checks the committed files
//! match this generator byte for byte.

use image::{Rgba, RgbaImage};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use std::path::Path;

/// Side of every generated texture, in pixels.
pub const SIZE: u32 = 256;

/// Names of the generated textures (file `textures/<name>.png`).
pub const NAMES: [&str; 9] = ["carpet", "plaster", "wood", "brushed_metal", "asphalt", "concrete", "brick", "glass", "ceiling_tiles"];

/// Periodic value noise on a `cells`×`cells` lattice that wraps at the texture edge.
struct Noise {
    cells: u32,
    values: Vec<f32>,
}

impl Noise {
    fn new(rng: &mut Pcg64Mcg, cells: u32) -> Self {
        Self { cells, values: (0..cells * cells).map(|_| rng.random::<f32>()).collect() }
    }

    /// Smoothly interpolated value at texture coordinates in [0, 1).
    fn at(&self, u: f32, v: f32) -> f32 {
        let (x, y) = (u * self.cells as f32, v * self.cells as f32);
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let s = |t: f32| t * t * (3.0 - 2.0 * t);
        let c = self.cells as i64;
        let get = |i: i64, j: i64| self.values[(i.rem_euclid(c) + j.rem_euclid(c) * c) as usize];
        let (i, j) = (x0 as i64, y0 as i64);
        let a = get(i, j) + (get(i + 1, j) - get(i, j)) * s(fx);
        let b = get(i, j + 1) + (get(i + 1, j + 1) - get(i, j + 1)) * s(fx);
        a + (b - a) * s(fy)
    }
}

/// Sum of octaves of periodic noise, in [0, 1].
fn fbm(layers: &[Noise], u: f32, v: f32) -> f32 {
    let (mut sum, mut weight, mut total) = (0.0, 1.0, 0.0);
    for n in layers {
        sum += n.at(u, v) * weight;
        total += weight;
        weight *= 0.5;
    }
    sum / total
}

fn octaves(rng: &mut Pcg64Mcg, base: u32, count: u32) -> Vec<Noise> {
    (0..count).map(|k| Noise::new(rng, base << k)).collect()
}

fn rgb(c: [f32; 3]) -> Rgba<u8> {
    let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    Rgba([q(c[0]), q(c[1]), q(c[2]), 255])
}

fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [0, 1, 2].map(|i| a[i] + (b[i] - a[i]) * t)
}

/// Generates the texture `name` (one of [`NAMES`]); `None` for an unknown name.
pub fn generate(name: &str) -> Option<RgbaImage> {
    let index = NAMES.iter().position(|n| *n == name)?;
    let mut rng = Pcg64Mcg::seed_from_u64(0x5137_6a70 + index as u64);
    let coarse = octaves(&mut rng, 4, 5);
    let fine = octaves(&mut rng, 32, 3);
    let mut img = RgbaImage::new(SIZE, SIZE);
    let grain: Vec<f32> = (0..SIZE * SIZE).map(|_| rng.random::<f32>()).collect();
    for (x, y, px) in img.enumerate_pixels_mut() {
        let (u, v) = (x as f32 / SIZE as f32, y as f32 / SIZE as f32);
        let g = grain[(x + y * SIZE) as usize];
        let c = fbm(&coarse, u, v);
        let f = fbm(&fine, u, v);
        let color = match name {
            "carpet" => {
                let tone = 0.38 + 0.10 * f + 0.10 * (g - 0.5) + 0.04 * c;
                [tone * 0.98, tone, tone * 1.04]
            }
            "plaster" => {
                let tone = 0.86 + 0.05 * c + 0.03 * (f - 0.5) + 0.015 * (g - 0.5);
                [tone, tone * 0.995, tone * 0.975]
            }
            "wood" => {
                let ring = ((v * 9.0 + 2.5 * c) * std::f32::consts::TAU).sin() * 0.5 + 0.5;
                mix([0.55, 0.36, 0.20], [0.40, 0.24, 0.12], ring * 0.7 + 0.3 * f)
            }
            "brushed_metal" => {
                let streak = fbm(&fine, u * 0.02, v) * 0.7 + 0.3 * g;
                let tone = 0.62 + 0.12 * (streak - 0.5);
                [tone, tone * 1.01, tone * 1.03]
            }
            "asphalt" => {
                let speck = if g > 0.97 { 0.18 } else { 0.0 };
                let tone = 0.30 + 0.05 * c + 0.05 * (f - 0.5) + speck;
                [tone, tone, tone * 1.02]
            }
            "concrete" => {
                let pit = if g > 0.985 { -0.12 } else { 0.0 };
                let tone = 0.58 + 0.10 * (c - 0.5) + 0.05 * (f - 0.5) + pit;
                [tone, tone * 0.99, tone * 0.96]
            }
            "brick" => {
                // 4 courses of 2 bricks per texture, running bond, 2-pixel mortar.
                let course = (v * 4.0).floor();
                let bu = (u * 2.0 + 0.5 * (course % 2.0)).fract();
                let bv = (v * 4.0).fract();
                let mortar = bu * 128.0 < 3.0 || bv * 64.0 < 3.0;
                if mortar {
                    let m = 0.70 + 0.08 * f;
                    [m, m * 0.97, m * 0.92]
                } else {
                    mix([0.55, 0.22, 0.15], [0.42, 0.16, 0.11], 0.6 * c + 0.4 * f + 0.1 * (g - 0.5))
                }
            }
            "glass" => {
                let t = 0.75 + 0.15 * c;
                [0.55 * t, 0.70 * t, 0.75 * t]
            }
            "ceiling_tiles" => {
                // 2 × 2 suspended-ceiling tiles (0.6 m each at uv_scale 1/1.2): mineral-fibre
                // speckle, a shadowed bevel and a 3-pixel grey T-bar grid.
                let (tu, tv) = ((u * 2.0).fract() * 128.0, (v * 2.0).fract() * 128.0);
                let edge = tu.min(tv).min(128.0 - tu).min(128.0 - tv);
                if edge < 1.5 {
                    [0.62, 0.62, 0.63]
                } else {
                    let bevel = if edge < 4.0 { 0.82 } else { 1.0 };
                    let pit = if g > 0.93 { -0.10 } else { 0.0 };
                    let tone = (0.88 + 0.03 * (f - 0.5) + 0.02 * c + pit) * bevel;
                    [tone, tone, tone * 0.99]
                }
            }
            _ => unreachable!(),
        };
        *px = rgb(color);
    }
    Some(img)
}

/// Writes every texture of [`NAMES`] as `dir/<name>.png`.
pub fn write_all(dir: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    for name in NAMES {
        let img = generate(name).expect("listed name");
        let tmp = dir.join(format!(".{name}.png.tmp"));
        img.save_with_format(&tmp, image::ImageFormat::Png).map_err(std::io::Error::other)?;
        std::fs::rename(&tmp, dir.join(format!("{name}.png")))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn textures_tile_seamlessly() {
        let img = generate("concrete").unwrap();
        // The coarse noise wraps: the mean step across the seam is like any other step.
        let step = |x0: u32, x1: u32| (0..SIZE).map(|y| (img.get_pixel(x0, y)[0] as f32 - img.get_pixel(x1, y)[0] as f32).abs()).sum::<f32>() / SIZE as f32;
        assert!(step(SIZE - 1, 0) < 3.0 * step(100, 101) + 4.0);
    }

    #[test]
    fn shipped_textures_match_the_generator() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("textures");
        for name in NAMES {
            let shipped = image::open(dir.join(format!("{name}.png"))).expect("shipped texture").to_rgba8();
            assert!(shipped == generate(name).unwrap(), "textures/{name}.png differs from the generator: run `simgap textures --out textures`");
        }
    }
}
