//! Camera poses and lens models: the geometry of how a camera sees the scene.
//!
//! Conventions (used everywhere in simgap): metres, right-handed, +Y up (glTF). In its own
//! frame a camera looks down −Z with +X right and +Y up. A [`Pose`] is world-from-camera.
//! Pixels: origin at the top-left corner of the image, +x right, +y down, pixel (i, j)
//! covers [i, i+1) × [j, j+1), so its centre is (i + 0.5, j + 0.5).

use glam::{Mat4, Quat, Vec2, Vec3};
use serde::Serialize;

/// Where a camera is and which way it looks: the world-from-camera rigid transform.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Pose {
    /// Camera centre in world coordinates (metres).
    pub position: Vec3,
    /// World-from-camera rotation.
    pub rotation: Quat,
}

impl Pose {
    /// A pose from a position and yaw/pitch/roll in degrees.
    ///
    /// Yaw turns about world +Y (0° looks down −Z, 90° looks down −X, i.e. yaw turns
    /// left); pitch then tilts about the camera's +X (positive looks up); roll then turns
    /// about the viewing axis (positive turns the image counter-clockwise).
    /// `rotation = Ry(yaw) · Rx(pitch) · Rz(roll)`.
    pub fn from_ypr_deg(position: Vec3, yaw: f32, pitch: f32, roll: f32) -> Self {
        let rotation = Quat::from_rotation_y(yaw.to_radians())
            * Quat::from_rotation_x(pitch.to_radians())
            * Quat::from_rotation_z(roll.to_radians());
        Self { position, rotation }
    }

    /// A pose at `eye` looking at `target` with world +Y as up.
    pub fn look_at(eye: Vec3, target: Vec3) -> Self {
        let view = Mat4::look_at_rh(eye, target, Vec3::Y);
        let (_, rotation, _) = view.inverse().to_scale_rotation_translation();
        Self { position: eye, rotation }
    }

    /// This pose followed by `local`, a pose in this pose's own frame (a camera mounted on
    /// a rig: `local` offsets the camera from the rig's pose).
    pub fn then(&self, local: &Pose) -> Pose {
        Pose { position: self.position + self.rotation * local.position, rotation: self.rotation * local.rotation }
    }

    /// The identity: no offset, no turn.
    pub const IDENTITY: Pose = Pose { position: Vec3::ZERO, rotation: Quat::IDENTITY };

    /// Whether this is exactly [`Pose::IDENTITY`] (an unmounted camera).
    pub fn is_identity(&self) -> bool {
        *self == Pose::IDENTITY
    }

    /// The 4×4 world-from-camera matrix.
    pub fn world_from_camera(&self) -> Mat4 {
        Mat4::from_rotation_translation(self.rotation, self.position)
    }

    /// The 4×4 camera-from-world (view) matrix.
    pub fn camera_from_world(&self) -> Mat4 {
        self.world_from_camera().inverse()
    }

    /// A world point in camera coordinates.
    pub fn to_camera(&self, world: Vec3) -> Vec3 {
        self.rotation.inverse() * (world - self.position)
    }

    /// Yaw, pitch, roll in degrees (the inverse of [`Pose::from_ypr_deg`]).
    pub fn ypr_deg(&self) -> (f32, f32, f32) {
        let (y, x, z) = self.rotation.to_euler(glam::EulerRot::YXZ);
        (y.to_degrees(), x.to_degrees(), z.to_degrees())
    }
}

/// How rays through the lens map to pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "model", rename_all = "snake_case")]
pub enum Lens {
    /// Ideal perspective projection; focal lengths and principal point in pixels.
    Pinhole { fx: f32, fy: f32, cx: f32, cy: f32 },
    /// Equidistant fisheye `r = f·θ` (θ: angle from the optical axis), with a circular
    /// image of radius `f·fov/2` around (cx, cy); pixels outside the circle see nothing.
    Fisheye { f: f32, cx: f32, cy: f32, fov_deg: f32 },
    /// Pinhole with Brown–Conrady radial-tangential distortion (OpenCV's k1, k2, p1, p2).
    RadTan { fx: f32, fy: f32, cx: f32, cy: f32, k1: f32, k2: f32, p1: f32, p2: f32 },
}

/// A camera's lens and image size: everything needed to map rays to pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Intrinsics {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// The lens model and its parameters.
    pub lens: Lens,
}

impl Intrinsics {
    /// A pinhole camera with the given horizontal field of view, principal point centred.
    pub fn pinhole_hfov(width: u32, height: u32, hfov_deg: f32) -> Self {
        let fx = width as f32 / 2.0 / (hfov_deg.to_radians() / 2.0).tan();
        let lens = Lens::Pinhole { fx, fy: fx, cx: width as f32 / 2.0, cy: height as f32 / 2.0 };
        Self { width, height, lens }
    }

    /// An equidistant fisheye whose image circle (field of view `fov_deg`) has diameter
    /// `circle` pixels, centred in the image.
    pub fn fisheye(width: u32, height: u32, fov_deg: f32, circle: f32) -> Self {
        let f = circle / 2.0 / (fov_deg.to_radians() / 2.0);
        let lens = Lens::Fisheye { f, cx: width as f32 / 2.0, cy: height as f32 / 2.0, fov_deg };
        Self { width, height, lens }
    }

    /// The same lens for an image of `width` × `height` pixels: focal lengths and the
    /// principal point scale with the image (by width and height respectively), so the
    /// field of view is kept. Used for `--size` overrides of a scene camera.
    pub fn resized(&self, width: u32, height: u32) -> Self {
        let (sx, sy) = (width as f32 / self.width as f32, height as f32 / self.height as f32);
        let lens = match self.lens {
            Lens::Pinhole { fx, fy, cx, cy } => Lens::Pinhole { fx: fx * sx, fy: fy * sy, cx: cx * sx, cy: cy * sy },
            Lens::Fisheye { f, cx, cy, fov_deg } => Lens::Fisheye { f: f * sx.min(sy), cx: cx * sx, cy: cy * sy, fov_deg },
            Lens::RadTan { fx, fy, cx, cy, k1, k2, p1, p2 } => Lens::RadTan { fx: fx * sx, fy: fy * sy, cx: cx * sx, cy: cy * sy, k1, k2, p1, p2 },
        };
        Self { width, height, lens }
    }

    /// True for lenses a plain perspective rasteriser cannot produce directly.
    pub fn needs_remap(&self) -> bool {
        !matches!(self.lens, Lens::Pinhole { .. })
    }

    /// The OpenCV-style 3×3 intrinsic matrix K (row-major), for x right, y down,
    /// z forward camera coordinates, i.e. glTF camera coordinates with y and z negated.
    /// For the fisheye, fx = fy = f (pixels per radian).
    pub fn k_matrix(&self) -> [[f32; 3]; 3] {
        let (fx, fy, cx, cy) = match self.lens {
            Lens::Pinhole { fx, fy, cx, cy } | Lens::RadTan { fx, fy, cx, cy, .. } => (fx, fy, cx, cy),
            Lens::Fisheye { f, cx, cy, .. } => (f, f, cx, cy),
        };
        [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    }

    /// The pixel (continuous coordinates) that sees the camera-space point `p`, or `None`
    /// when the lens cannot see it.
    pub fn project(&self, p: Vec3) -> Option<Vec2> {
        // OpenCV-style coordinates: x right, y down, z forward.
        let (x, y, z) = (p.x, -p.y, -p.z);
        let pixel = match self.lens {
            Lens::Pinhole { fx, fy, cx, cy } => {
                if z <= 1e-6 {
                    return None;
                }
                Vec2::new(cx + fx * x / z, cy + fy * y / z)
            }
            Lens::RadTan { fx, fy, cx, cy, k1, k2, p1, p2 } => {
                if z <= 1e-6 {
                    return None;
                }
                let d = distort(Vec2::new(x / z, y / z), k1, k2, p1, p2);
                Vec2::new(cx + fx * d.x, cy + fy * d.y)
            }
            Lens::Fisheye { f, cx, cy, fov_deg } => {
                let theta = (x * x + y * y).sqrt().atan2(z);
                if theta > fov_deg.to_radians() / 2.0 {
                    return None;
                }
                let phi = y.atan2(x);
                Vec2::new(cx + f * theta * phi.cos(), cy + f * theta * phi.sin())
            }
        };
        let inside = pixel.x >= 0.0 && pixel.y >= 0.0 && pixel.x < self.width as f32 && pixel.y < self.height as f32;
        inside.then_some(pixel)
    }

    /// The unit camera-space ray through continuous pixel coordinates `px`, or `None`
    /// for pixels the lens does not cover (outside a fisheye's circle).
    pub fn unproject(&self, px: Vec2) -> Option<Vec3> {
        let cv = match self.lens {
            Lens::Pinhole { fx, fy, cx, cy } => Vec3::new((px.x - cx) / fx, (px.y - cy) / fy, 1.0),
            Lens::RadTan { fx, fy, cx, cy, k1, k2, p1, p2 } => {
                let u = undistort(Vec2::new((px.x - cx) / fx, (px.y - cy) / fy), k1, k2, p1, p2)?;
                Vec3::new(u.x, u.y, 1.0)
            }
            Lens::Fisheye { f, cx, cy, fov_deg } => {
                let d = Vec2::new(px.x - cx, px.y - cy);
                let theta = d.length() / f;
                if theta > fov_deg.to_radians() / 2.0 {
                    return None;
                }
                let phi = d.y.atan2(d.x);
                Vec3::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos())
            }
        };
        Some(Vec3::new(cv.x, -cv.y, -cv.z).normalize())
    }
}

/// Brown–Conrady distortion of normalised image coordinates.
fn distort(p: Vec2, k1: f32, k2: f32, p1: f32, p2: f32) -> Vec2 {
    let r2 = p.length_squared();
    let radial = 1.0 + k1 * r2 + k2 * r2 * r2;
    Vec2::new(
        p.x * radial + 2.0 * p1 * p.x * p.y + p2 * (r2 + 2.0 * p.x * p.x),
        p.y * radial + p1 * (r2 + 2.0 * p.y * p.y) + 2.0 * p2 * p.x * p.y,
    )
}

/// Inverts [`distort`] by Newton iterations; `None` where it does not converge (far
/// outside the region where the distortion model is monotonic).
fn undistort(d: Vec2, k1: f32, k2: f32, p1: f32, p2: f32) -> Option<Vec2> {
    let mut p = d;
    for _ in 0..30 {
        let e = distort(p, k1, k2, p1, p2) - d;
        if e.length() < 1e-7 {
            return Some(p);
        }
        // numeric Jacobian
        let h = 1e-4;
        let jx = (distort(p + Vec2::new(h, 0.0), k1, k2, p1, p2) - distort(p, k1, k2, p1, p2)) / h;
        let jy = (distort(p + Vec2::new(0.0, h), k1, k2, p1, p2) - distort(p, k1, k2, p1, p2)) / h;
        let det = jx.x * jy.y - jy.x * jx.y;
        if det.abs() < 1e-9 {
            return None;
        }
        p -= Vec2::new(jy.y * e.x - jy.x * e.y, -jx.y * e.x + jx.x * e.y) / det;
    }
    (( distort(p, k1, k2, p1, p2) - d).length() < 1e-4).then_some(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip(k: Intrinsics) {
        for j in (0..k.height).step_by(7) {
            for i in (0..k.width).step_by(7) {
                let px = Vec2::new(i as f32 + 0.5, j as f32 + 0.5);
                if let Some(ray) = k.unproject(px) {
                    let back = k.project(ray * 3.0).expect("a ray the lens casts projects back");
                    assert!((back - px).length() < 1e-2, "{px} -> {back} for {:?}", k.lens);
                }
            }
        }
    }

    #[test]
    fn lenses_round_trip() {
        round_trip(Intrinsics::pinhole_hfov(64, 48, 70.0));
        round_trip(Intrinsics::fisheye(160, 120, 190.0, 118.0));
        let mut k = Intrinsics::pinhole_hfov(64, 48, 80.0);
        if let Lens::Pinhole { fx, fy, cx, cy } = k.lens {
            k.lens = Lens::RadTan { fx, fy, cx, cy, k1: -0.25, k2: 0.05, p1: 0.001, p2: -0.002 };
        }
        round_trip(k);
    }

    #[test]
    fn pinhole_centre_and_axes() {
        let k = Intrinsics::pinhole_hfov(100, 80, 90.0);
        assert_eq!(k.project(Vec3::new(0.0, 0.0, -1.0)), Some(Vec2::new(50.0, 40.0)));
        // +X is right, +Y is up (smaller row index).
        let right = k.project(Vec3::new(0.5, 0.0, -1.0)).unwrap();
        let up = k.project(Vec3::new(0.0, 0.5, -1.0)).unwrap();
        assert!((right.x - 75.0).abs() < 1e-4 && (up.y - 15.0).abs() < 1e-4);
        assert_eq!(k.project(Vec3::new(0.0, 0.0, 1.0)), None);
    }

    #[test]
    fn fisheye_sees_behind_the_image_plane() {
        let k = Intrinsics::fisheye(160, 120, 200.0, 118.0);
        // 95° off-axis is visible with a 200° lens, at radius f·θ.
        let a = 95f32.to_radians();
        let px = k.project(Vec3::new(a.sin(), 0.0, -a.cos())).unwrap();
        let Lens::Fisheye { f, .. } = k.lens else { unreachable!() };
        assert!((px.x - 80.0 - f * a).abs() < 1e-3);
        assert!(k.unproject(Vec2::new(1.0, 1.0)).is_none(), "corner is outside the circle");
    }

    #[test]
    fn ypr_convention() {
        let p = Pose::from_ypr_deg(Vec3::ZERO, 90.0, 0.0, 0.0);
        let fwd = p.rotation * Vec3::NEG_Z;
        assert!((fwd - Vec3::NEG_X).length() < 1e-6, "yaw 90 looks down -X");
        let p = Pose::from_ypr_deg(Vec3::ZERO, 0.0, 30.0, 0.0);
        assert!((p.rotation * Vec3::NEG_Z).y > 0.49, "positive pitch looks up");
        let (y, x, r) = Pose::from_ypr_deg(Vec3::ZERO, 20.0, -10.0, 5.0).ypr_deg();
        assert!((y - 20.0).abs() < 1e-3 && (x + 10.0).abs() < 1e-3 && (r - 5.0).abs() < 1e-3);
    }
}
