//! Seeding: every random draw of frame `i` comes from generators seeded with
//! `frame_seed(seed, i)`, one independent stream per concern (pose, randomisation,
//! sensor), so frames are reproducible one by one and switching one factor on or off
//! does not change the others' draws.

use rand::SeedableRng;
use rand_pcg::Pcg64;

/// SplitMix64's finaliser: a bijective 64-bit mix.
pub fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// FNV-1a of a string, for salts and keys.
fn fnv(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

/// The seed of frame `index` of a dataset with seed `seed`.
pub fn frame_seed(seed: u64, index: u64) -> u64 {
    mix(mix(seed ^ 0x5349_4d47_4150) ^ mix(index.wrapping_add(0x9e37_79b9_7f4a_7c15)))
}

/// The generator of one concern (`salt`) of frame `index`.
pub fn stream(seed: u64, index: u64, salt: &str) -> Pcg64 {
    Pcg64::seed_from_u64(mix(frame_seed(seed, index) ^ fnv(salt)))
}

/// A standard normal draw (Box–Muller) from `rng`.
pub fn standard_normal(rng: &mut Pcg64) -> f32 {
    use rand::Rng;
    let u1: f32 = rng.random_range(f32::EPSILON..1.0);
    let u2: f32 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// A uniform number in [0, 1) from `(seed, key)`.
pub fn unit_hash(seed: u64, key: &str) -> f64 {
    (mix(mix(seed) ^ fnv(key)) >> 11) as f64 / (1u64 << 53) as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_depend_on_seed_index_and_salt_only() {
        let a: u64 = stream(7, 3, "pose").random();
        assert_eq!(a, stream(7, 3, "pose").random::<u64>());
        assert_ne!(a, stream(7, 4, "pose").random::<u64>());
        assert_ne!(a, stream(8, 3, "pose").random::<u64>());
        assert_ne!(a, stream(7, 3, "sensor").random::<u64>());
    }

    #[test]
    fn unit_hash_is_roughly_uniform() {
        let n = 10_000;
        let below = (0..n).filter(|i| unit_hash(1, &format!("cell:{i}")) < 0.25).count();
        assert!((2200..2800).contains(&below), "{below} of {n} below 0.25");
    }
}
