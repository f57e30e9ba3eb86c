//! Lens remapping for lenses a rasteriser cannot produce directly (fisheye, radial-
//! tangential distortion): the scene is rendered into up to six 90° cube faces around the
//! camera and every output pixel reads the face its lens ray leaves through.

use crate::scene::Intrinsics;
use glam::{Mat4, Vec2, Vec3, Vec4};

/// The forward axis and up vector of each cube face, in camera coordinates, in the
/// order +X, −X, +Y, −Y, +Z, −Z.
pub const FACES: [(Vec3, Vec3); 6] = [
    (Vec3::X, Vec3::Y),
    (Vec3::NEG_X, Vec3::Y),
    (Vec3::Y, Vec3::Z),
    (Vec3::NEG_Y, Vec3::NEG_Z),
    (Vec3::Z, Vec3::Y),
    (Vec3::NEG_Z, Vec3::Y),
];

/// Face-from-camera rotation of cube face `f`.
pub fn face_from_camera(f: usize) -> Mat4 {
    let (forward, up) = FACES[f];
    Mat4::look_at_rh(Vec3::ZERO, forward, up)
}

/// The cube face a camera-space direction leaves through.
pub fn face_of(dir: Vec3) -> usize {
    (0..6).max_by(|&a, &b| FACES[a].0.dot(dir).total_cmp(&FACES[b].0.dot(dir))).unwrap_or(5)
}

/// The per-pixel ray table of a lens and which cube faces it needs.
#[derive(Debug, Clone, PartialEq)]
pub struct RayTable {
    /// One entry per output pixel: xyz the unit camera-space ray through the pixel
    /// centre, w = 1 where the lens sees, 0 outside its image (fisheye border).
    pub rays: Vec<Vec4>,
    /// Whether each face of [`FACES`] is hit by any ray.
    pub faces_used: [bool; 6],
    /// Cube face side in pixels.
    pub face_size: u32,
}

impl RayTable {
    /// Builds the table for `k`, with faces sized so their texel density at least
    /// matches the lens at the image centre.
    pub fn new(k: &Intrinsics) -> Self {
        let mut rays = Vec::with_capacity((k.width * k.height) as usize);
        let mut faces_used = [false; 6];
        for y in 0..k.height {
            for x in 0..k.width {
                match k.unproject(Vec2::new(x as f32 + 0.5, y as f32 + 0.5)) {
                    Some(d) => {
                        faces_used[face_of(d)] = true;
                        rays.push(d.extend(1.0));
                    }
                    None => rays.push(Vec4::ZERO),
                }
            }
        }
        let [[fx, _, _], [_, fy, _], _] = k.k_matrix();
        // A 90° face of side F samples F/2 pixels per unit tangent at its centre.
        let face_size = ((2.0 * fx.max(fy)).ceil() as u32).clamp(16, 4096).next_multiple_of(8);
        RayTable { rays, faces_used, face_size }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_face_looks_down_its_axis() {
        for (f, (forward, _)) in FACES.iter().enumerate() {
            let p = face_from_camera(f).transform_vector3(*forward);
            assert!((p - Vec3::NEG_Z).length() < 1e-6, "face {f}");
            assert_eq!(face_of(*forward), f);
        }
    }

    #[test]
    fn narrow_lens_skips_back_faces() {
        let mut k = Intrinsics::pinhole_hfov(64, 48, 80.0);
        if let crate::scene::Lens::Pinhole { fx, fy, cx, cy } = k.lens {
            k.lens = crate::scene::Lens::RadTan { fx, fy, cx, cy, k1: -0.2, k2: 0.0, p1: 0.0, p2: 0.0 };
        }
        let t = RayTable::new(&k);
        assert!(t.faces_used[5] && !t.faces_used[4], "{:?}", t.faces_used);
        let fish = RayTable::new(&Intrinsics::fisheye(64, 64, 200.0, 64.0));
        assert!(fish.faces_used.iter().filter(|u| **u).count() >= 5);
        assert!(fish.rays[0].w == 0.0, "corner pixel is outside the circle");
    }
}
