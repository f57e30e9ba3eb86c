//! The tone curve the shader maps radiance with (`aces` in `shaders/scene.wgsl`:
//! Narkowicz's fit of ACES, clamped to [0, 1]) and its inverse, for work on the CPU that
//! must undo it (baking photo textures: a ratio of radiances, not of tone-mapped colours).

use glam::Vec3;

/// The shader's tone curve of exposed linear radiance `x` (per channel).
pub fn aces(x: f32) -> f32 {
    (x * (2.51 * x + 0.03) / (x * (2.43 * x + 0.59) + 0.14)).clamp(0.0, 1.0)
}

/// The radiance [`aces`] maps to `y`; `y` is held below 0.999 (white is clipped: any
/// radiance above ≈ 5.6 maps there).
pub fn aces_inverse(y: f32) -> f32 {
    let y = y.clamp(0.0, 0.999);
    // y (2.43 x² + 0.59 x + 0.14) = 2.51 x² + 0.03 x, the positive root in x.
    let (a, b, c) = (2.43 * y - 2.51, 0.59 * y - 0.03, 0.14 * y);
    let disc = (b * b - 4.0 * a * c).max(0.0);
    ((-b - disc.sqrt()) / (2.0 * a)).max(0.0)
}

/// [`aces_inverse`] per channel.
pub fn aces_inverse3(y: Vec3) -> Vec3 {
    Vec3::new(aces_inverse(y.x), aces_inverse(y.y), aces_inverse(y.z))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_inverse_undoes_the_curve() {
        for x in [0.0f32, 0.001, 0.05, 0.3, 1.0, 2.0, 4.0] {
            let back = aces_inverse(aces(x));
            assert!((back - x).abs() <= 1e-3 * x.max(1.0), "{x} → {} → {back}", aces(x));
        }
        // By hand: aces(1) = 2.54 / 3.16.
        assert!((aces(1.0) - 2.54 / 3.16).abs() < 1e-6);
        assert!(aces_inverse(1.0).is_finite() && aces_inverse(1.0) > 5.0);
    }
}
