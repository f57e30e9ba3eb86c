//! Colour helpers: correlated colour temperature to linear RGB, sRGB transfer functions.

use glam::Vec3;

/// The sRGB electro-optical transfer: encoded [0, 1] to linear [0, 1].
pub fn srgb_to_linear(c: f32) -> f32 {
    if c <= 0.04045 { c / 12.92 } else { ((c + 0.055) / 1.055).powf(2.4) }
}

/// Linear [0, 1] to sRGB-encoded [0, 1].
pub fn linear_to_srgb(c: f32) -> f32 {
    if c <= 0.0031308 { c * 12.92 } else { 1.055 * c.powf(1.0 / 2.4) - 0.055 }
}

/// Rec. 709 luminance of a linear RGB colour.
pub fn luminance(c: Vec3) -> f32 {
    c.dot(Vec3::new(0.2126, 0.7152, 0.0722))
}

/// Linear RGB of a black body at `kelvin` (1000–40000 K), scaled to unit luminance.
///
/// Uses the Planckian locus approximation of Kim et al. (2002) to CIE xy, then XYZ to
/// linear sRGB; accurate to a few percent in chromaticity, enough for lighting.
pub fn kelvin_to_rgb(kelvin: f32) -> Vec3 {
    let t = kelvin.clamp(1667.0, 25000.0) as f64;
    let x = if t <= 4000.0 {
        -0.2661239e9 / t.powi(3) - 0.2343589e6 / t.powi(2) + 0.8776956e3 / t + 0.179910
    } else {
        -3.0258469e9 / t.powi(3) + 2.1070379e6 / t.powi(2) + 0.2226347e3 / t + 0.240390
    };
    let y = if t <= 2222.0 {
        -1.1063814 * x.powi(3) - 1.34811020 * x.powi(2) + 2.18555832 * x - 0.20219683
    } else if t <= 4000.0 {
        -0.9549476 * x.powi(3) - 1.37418593 * x.powi(2) + 2.09137015 * x - 0.16748867
    } else {
        3.0817580 * x.powi(3) - 5.87338670 * x.powi(2) + 3.75112997 * x - 0.37001483
    };
    let (xx, yy, zz) = (x / y, 1.0, (1.0 - x - y) / y);
    let r = 3.2406 * xx - 1.5372 * yy - 0.4986 * zz;
    let g = -0.9689 * xx + 1.8758 * yy + 0.0415 * zz;
    let b = 0.0557 * xx - 0.2040 * yy + 1.0570 * zz;
    let rgb = Vec3::new(r as f32, g as f32, b as f32).max(Vec3::ZERO);
    rgb / luminance(rgb).max(1e-6)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warm_is_red_cool_is_blue_d65_is_white() {
        let warm = kelvin_to_rgb(2700.0);
        let cool = kelvin_to_rgb(10000.0);
        let d65 = kelvin_to_rgb(6504.0);
        assert!(warm.x > warm.z * 2.0 && cool.z > cool.x);
        assert!((d65.x - d65.z).abs() < 0.08 && (luminance(d65) - 1.0).abs() < 1e-4, "{d65}");
    }

    #[test]
    fn srgb_round_trip() {
        for i in 0..=20 {
            let c = i as f32 / 20.0;
            assert!((linear_to_srgb(srgb_to_linear(c)) - c).abs() < 1e-5);
        }
        assert!((linear_to_srgb(0.5) - 0.7354).abs() < 1e-3);
    }
}
