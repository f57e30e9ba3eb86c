//! The lighting draw: a preset, the sun, colour temperature, lamps and the ambient.

use super::{LightingDraw, LightingRanges, Preset, Randomizer};
use crate::render::Lighting;
use crate::scene::color::kelvin_to_rgb;
use crate::scene::Light;
use rand::Rng;
use rand_pcg::Pcg64;

impl Randomizer {
    pub(super) fn draw_lighting(&self, l: &LightingRanges, rng: &mut Pcg64, lighting: &mut Lighting) -> LightingDraw {
        let preset = (!l.presets.is_empty()).then(|| l.presets[rng.random_range(0..l.presets.len())]);
        let (pe, pi, pa, pt, ev) = preset.map_or((None, None, None, None, 0.0), |p| {
            let (e, i, a, t, ev) = p.ranges();
            (Some(e), Some(i), Some(a), Some(t), ev)
        });
        let azimuth = l.sun_azimuth_deg.map(|s| s.sample(rng));
        let elevation = l.sun_elevation_deg.or(pe).map(|s| s.sample(rng));
        let illuminance = l.sun_illuminance.or(pi).map(|s| s.sample(rng));
        let temperature = l.color_temperature_k.or(pt).map(|s| s.sample(rng));
        let ambient_scale = l.ambient_scale.or(pa).map_or(1.0, |s| s.sample(rng));
        let lamps_on = preset == Some(Preset::Night) || rng.random::<f32>() < l.lamps_on;
        let lamp_intensity = l.lamp_intensity.sample(rng);
        let mut sun = None;
        let has_sun = lighting.lights.iter().any(|x| matches!(x, Light::Sun { .. }));
        lighting.lights.retain_mut(|light| match light {
            Light::Sun { direction, illuminance: lux, color } => {
                let (az0, el0) = (direction.x.atan2(-direction.z).to_degrees(), direction.y.clamp(-1.0, 1.0).asin().to_degrees());
                let (az, el) = (azimuth.unwrap_or(az0), elevation.unwrap_or(el0));
                *direction = crate::scene::sun_direction(az, el.max(0.5));
                *lux = illuminance.unwrap_or(*lux);
                if let Some(t) = temperature {
                    *color = kelvin_to_rgb(t);
                }
                sun = Some([az, el, *lux]);
                *lux > 0.0 && el > 0.0
            }
            Light::Point { intensity, color, range, .. } | Light::Spot { intensity, color, range, .. } => {
                *intensity *= lamp_intensity;
                *range *= lamp_intensity.max(0.0).sqrt();
                if let Some(t) = temperature {
                    *color = kelvin_to_rgb(t);
                }
                lamps_on && *intensity > 0.0
            }
        });
        lighting.ambient.sky *= ambient_scale;
        lighting.ambient.ground *= ambient_scale;
        // Drawn last, and only at dusk and night, so day draws are what they always were.
        let sky = preset.and_then(Preset::sky).map(|(dim, tint)| tint * dim.sample(rng));
        if let Some(f) = sky {
            lighting.background *= f;
            if let Some(fog) = &mut lighting.fog {
                fog.color *= f;
            }
        }
        LightingDraw { preset, sun, color_temperature_k: temperature, ambient_scale, lamps_on, lamp_intensity, ev_offset: if has_sun { ev } else { 0.0 }, sky: sky.map(|f| f.to_array()) }
    }
}

#[cfg(test)]
mod tests {
    use super::super::Randomizer;
    use crate::scene::Pose;
    use glam::Vec3;

    #[test]
    fn dusk_and_night_dim_and_tint_the_sky_and_fog_and_day_keeps_them() {
        let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/t.toml"));
        let text = |preset: &str| format!("[scene]\nname = \"t\"\nbackground = [0.6, 0.7, 0.9]\n[[materials]]\nname = \"m\"\n[[cameras]]\nname = \"c\"\nmodel = \"pinhole\"\nresolution = [8, 8]\nhfov_deg = 90\nposition = [0, 1.5, 0]\n[[lights]]\nkind = \"sun\"\nazimuth_deg = 100\nelevation_deg = 40\n[[randomization]]\nname = \"p\"\n[randomization.lighting]\npresets = [\"{preset}\"]\n[randomization.weather]\nfog = 1.0\n");
        for (preset, dim, tint) in [("day", None, Vec3::ONE), ("dusk", Some((0.35, 0.7)), Vec3::new(1.0, 0.72, 0.55)), ("night", Some((0.02, 0.06)), Vec3::new(0.45, 0.55, 1.0))] {
            let t = text(preset);
            let mut scene = crate::scene::load_str(&t, path).unwrap();
            let background = scene.background;
            let profile = crate::dataset::config::parse(&t, path).unwrap().profiles.remove(0);
            let r = Randomizer::new(&mut scene, profile).unwrap();
            for index in 0..20 {
                let f = r.draw(3, index, Pose::from_ypr_deg(Vec3::new(0.0, 1.5, 0.0), 0.0, 0.0, 0.0), None);
                let fog = f.lighting.fog.expect("fog = 1").color;
                let sky = f.draws.lighting.as_ref().unwrap().sky;
                match dim {
                    None => {
                        assert_eq!((f.lighting.background, sky), (background, None));
                        assert_eq!(fog, Vec3::new(0.7, 0.72, 0.75));
                    }
                    Some((lo, hi)) => {
                        // The same factor on every channel of both, within the preset's range.
                        let factor = Vec3::from_array(sky.unwrap());
                        let k = factor.x / tint.x;
                        assert!(k >= lo - 1e-6 && k <= hi + 1e-6, "{preset}: {k}");
                        assert!((factor - tint * k).abs().max_element() < 1e-6);
                        assert!((f.lighting.background - background * factor).abs().max_element() < 1e-6);
                        assert!((fog - Vec3::new(0.7, 0.72, 0.75) * factor).abs().max_element() < 1e-6);
                    }
                }
            }
        }
    }
}
