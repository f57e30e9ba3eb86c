//! The materials draw: hue, saturation, value, roughness, texture swaps and UVs, and the
//! HSV shift it applies.

use super::{MaterialDraw, MaterialRanges, Randomizer};
use crate::scene::Material;
use glam::{Vec2, Vec3};
use rand::Rng;
use rand_pcg::Pcg64;

/// Hue rotation, saturation and value scaling of a linear RGB colour (in HSV space).
pub fn shift_hsv(c: Vec3, hue_deg: f32, saturation: f32, value: f32) -> Vec3 {
    let (max, min) = (c.max_element(), c.min_element());
    let delta = max - min;
    let mut h = if delta <= 1e-6 {
        0.0
    } else if max == c.x {
        60.0 * ((c.y - c.z) / delta).rem_euclid(6.0)
    } else if max == c.y {
        60.0 * ((c.z - c.x) / delta + 2.0)
    } else {
        60.0 * ((c.x - c.y) / delta + 4.0)
    };
    let s = if max <= 1e-6 { 0.0 } else { delta / max };
    h = (h + hue_deg).rem_euclid(360.0);
    let (s, v) = ((s * saturation).clamp(0.0, 1.0), (max * value).clamp(0.0, 1.0));
    let cc = v * s;
    let x = cc * (1.0 - ((h / 60.0).rem_euclid(2.0) - 1.0).abs());
    let m = v - cc;
    let (r, g, b) = match (h / 60.0) as u32 {
        0 => (cc, x, 0.0),
        1 => (x, cc, 0.0),
        2 => (0.0, cc, x),
        3 => (0.0, x, cc),
        4 => (x, 0.0, cc),
        _ => (cc, 0.0, x),
    };
    Vec3::new(r + m, g + m, b + m)
}

impl Randomizer {
    pub(super) fn draw_materials(&self, m: &MaterialRanges, rng: &mut Pcg64, materials: &mut [Material]) -> Vec<MaterialDraw> {
        let mut out = Vec::new();
        for mat in materials.iter_mut().take(self.distractor_material) {
            let hsv = [m.hue_deg.sample(rng), m.saturation.sample(rng), m.value.sample(rng)];
            let roughness = m.roughness.sample(rng);
            let swap = mat.texture.is_some() && rng.random::<f32>() < m.texture_swap && self.swap_pool.len() > 1;
            let texture = swap.then(|| rng.random_range(0..self.swap_pool.len()));
            let uv = [m.uv_offset.sample(rng), m.uv_offset.sample(rng), m.uv_scale.sample(rng)];
            // A photo texture's UVs address its atlas slot: the draws are made (so every
            // other material's stay the same) but neither moves nor swaps it.
            let (texture, uv) = if mat.photo { (None, [0.0, 0.0, 1.0]) } else { (texture, uv) };
            if mat.emissive.max_element() <= 0.0 {
                mat.base_color = shift_hsv(mat.base_color, hsv[0], hsv[1], hsv[2]);
            }
            mat.roughness = (mat.roughness * roughness).clamp(0.03, 1.0);
            if let Some(t) = texture {
                mat.texture = Some(self.swap_pool[t].0);
            }
            mat.uv_offset = Vec2::new(uv[0], uv[1]);
            mat.uv_scale *= uv[2];
            out.push(MaterialDraw { material: mat.name.clone(), hsv, roughness, texture: texture.map(|t| self.swap_pool[t].1.clone()), uv });
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn photo_textures_are_never_moved_or_swapped_nor_lent_to_other_materials() {
        let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/t.toml"));
        let mats: String = [("a", "plaster"), ("b", "wood"), ("c", "carpet")].iter().map(|(n, t)| format!("[[materials]]\nname = \"{n}\"\ntexture = \"../textures/{t}.png\"\n")).collect();
        let text = format!("[scene]\nname = \"t\"\n{mats}[[cameras]]\nname = \"c\"\nmodel = \"pinhole\"\nresolution = [8, 8]\nhfov_deg = 90\nposition = [0, 1.5, 0]\n[[randomization]]\nname = \"p\"\n[randomization.materials]\ntexture_swap = 1.0\nuv_offset = [0, 1]\nuv_scale = [0.5, 2]\n");
        let mut scene = crate::scene::load_str(&text, path).unwrap();
        // Material b as a photo texture's piece reads texture 1 (its atlas page).
        scene.materials[1].photo = true;
        let profile = crate::dataset::config::parse(&text, path).unwrap().profiles.remove(0);
        let r = Randomizer::new(&mut scene, profile).unwrap();
        let mut swapped = 0;
        for index in 0..40 {
            let f = r.draw(5, index, crate::scene::Pose::IDENTITY, None);
            let (a, b) = (&f.materials[0], &f.materials[1]);
            assert_eq!((b.texture, b.uv_offset, b.uv_scale), (Some(1), Vec2::ZERO, Vec2::ONE), "frame {index}");
            assert_ne!(a.texture, Some(1), "frame {index}: the page is not in the swap pool");
            swapped += usize::from(a.texture == Some(2));
            assert!(a.uv_offset != Vec2::ZERO, "other materials still move");
        }
        assert!(swapped > 5 && swapped < 35, "{swapped} of 40 swaps to the other texture");
    }

    #[test]
    fn hsv_shift_keeps_grey_grey_and_rotates_hue() {
        let grey = shift_hsv(Vec3::splat(0.4), 120.0, 1.0, 1.0);
        assert!((grey - Vec3::splat(0.4)).abs().max_element() < 1e-5);
        let red_to_green = shift_hsv(Vec3::new(0.8, 0.0, 0.0), 120.0, 1.0, 1.0);
        assert!((red_to_green - Vec3::new(0.0, 0.8, 0.0)).abs().max_element() < 1e-5, "{red_to_green}");
        let darker = shift_hsv(Vec3::new(0.8, 0.4, 0.2), 0.0, 1.0, 0.5);
        assert!((darker - Vec3::new(0.4, 0.2, 0.1)).abs().max_element() < 1e-5, "{darker}");
    }
}
