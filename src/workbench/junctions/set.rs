//! A junction *set*: `count` distinct junctions drawn from one seed — 3- or 4-way, arm
//! directions turned off the axes (skewed and Y-like junctions), lanes,
//! lane and sidewalk widths, building heights, facades, shop signs, parked cars and
//! traffic lights — each written as a scene of its own from a base scene file (materials,
//! lights, camera, the drive pose set and the lighting profiles), with the drive pose set
//! fitted to its arms. Splits are by junction: the first `splits[0]` train, the next
//! `splits[1]` validate, the rest test.

use crate::dataset::rng::stream;
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// `[junctions]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JunctionSet {
    /// Base scene file (one `[[junction]]`, whose keys the set's junctions start from).
    pub scene: PathBuf,
    /// The base scene's drive pose set (`kind = "junction"`).
    pub pose_set: String,
    /// Junctions per split: train, validation, test.
    pub splits: [usize; 3],
    /// Seed of the junctions' parameters (each junction's builder seed comes from it).
    #[serde(default)]
    pub seed: u64,
    /// Share of 4-way junctions (the rest are 3-way).
    #[serde(default = "half")]
    pub four_way: f64,
    /// Lanes per direction, `[min, max]`.
    #[serde(default = "lanes")]
    pub lanes: [u32; 2],
    /// Lane width range (m).
    #[serde(default = "lane_width")]
    pub lane_width: [f64; 2],
    /// Sidewalk width range (m).
    #[serde(default = "sidewalk_width")]
    pub sidewalk_width: [f64; 2],
    /// Lowest and highest building of the set (m); each junction draws its own span in it.
    #[serde(default = "building_height")]
    pub building_height: [f64; 2],
    /// Share of junctions with traffic lights.
    #[serde(default = "half")]
    pub traffic_lights: f64,
    /// Most parked cars per arm (junctions with two lanes or more).
    #[serde(default = "parked_cars")]
    pub parked_cars: u32,
    /// Each arm's direction is turned off the axes by up to this many degrees (at most
    /// 14, so that the two arms of a through road stay within 28° of straight and a drive
    /// along them is still `straight`).
    #[serde(default = "arm_jitter")]
    pub arm_jitter_deg: f64,
    /// A 3-way junction's stem is turned by up to this many degrees more (at most 40):
    /// T-junctions become skewed, Y-like ones.
    #[serde(default = "stem_skew")]
    pub stem_skew_deg: f64,
}

fn arm_jitter() -> f64 {
    10.0
}
fn stem_skew() -> f64 {
    25.0
}

fn half() -> f64 {
    0.5
}
fn lanes() -> [u32; 2] {
    [1, 2]
}
fn lane_width() -> [f64; 2] {
    [3.0, 3.6]
}
fn sidewalk_width() -> [f64; 2] {
    [2.5, 4.5]
}
fn building_height() -> [f64; 2] {
    [6.0, 30.0]
}
fn parked_cars() -> u32 {
    2
}

/// One junction of the set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Junction {
    /// `j00`, `j01`, ...
    pub name: String,
    /// `train`, `val` or `test`.
    pub split: String,
    /// 3 or 4.
    pub arms: u32,
    /// Compass direction of each arm (degrees, 0 = north = −Z, 90 = east = +X), in order:
    /// near the axes (east, south, west, and north when 4-way), turned by the set's jitter.
    pub arms_deg: Vec<f64>,
    /// Lanes per direction.
    pub lanes: u32,
    /// Lane width (m).
    pub lane_width: f64,
    /// Sidewalk width (m).
    pub sidewalk_width: f64,
    /// Building height span (m).
    pub building_height: [f64; 2],
    /// Traffic lights at the stop lines.
    pub traffic_lights: bool,
    /// The builder's seed (buildings, facades, signs, trees, cars).
    pub seed: u64,
}

impl Junction {
    /// Road half-width (m): lanes × lane width.
    pub fn half_width(&self) -> f64 {
        f64::from(self.lanes) * self.lane_width
    }

    /// Distance from the centre to where drives may start turning (m): the junction
    /// box's reach along its longest arm.
    pub fn box_half(&self) -> f64 {
        let arms: Vec<f32> = self.arms_deg.iter().map(|a| *a as f32).collect();
        f64::from(crate::scene::junction::box_reach(&arms, self.half_width() as f32))
    }
}

impl JunctionSet {
    /// Checks the ranges.
    pub fn check(&self) -> Result<(), String> {
        let total: usize = self.splits.iter().sum();
        if self.splits[0] == 0 || self.splits[1] == 0 || self.splits[2] == 0 || total > 1000 {
            return Err(format!("junctions.splits {:?}: at least one junction per split, at most 1000 in all", self.splits));
        }
        let ordered = |r: [f64; 2], lo: f64, hi: f64| r[0] <= r[1] && r[0] >= lo && r[1] <= hi;
        if !(0.0..=1.0).contains(&self.four_way) || !(0.0..=1.0).contains(&self.traffic_lights) {
            return Err("junctions.four_way and junctions.traffic_lights are shares in [0, 1]".into());
        }
        let lanes_ok = self.lanes[0] >= 1 && self.lanes[0] <= self.lanes[1] && self.lanes[1] <= 4;
        let ranges_ok = ordered(self.lane_width, 2.0, 6.0) && ordered(self.sidewalk_width, 1.0, 20.0) && ordered(self.building_height, 3.0, 300.0);
        if !(0.0..=14.0).contains(&self.arm_jitter_deg) || !(0.0..=40.0).contains(&self.stem_skew_deg) {
            return Err(format!("junctions.arm_jitter_deg {} (0 to 14) or junctions.stem_skew_deg {} (0 to 40) out of range", self.arm_jitter_deg, self.stem_skew_deg));
        }
        if !lanes_ok || !ranges_ok || self.parked_cars > 10 {
            return Err("junctions: lanes within 1..=4, lane_width within [2, 6], sidewalk_width within [1, 20], building_height within [3, 300] (each [min, max]), parked_cars ≤ 10".into());
        }
        Ok(())
    }

    /// The junctions, each drawn from (seed, k) alone.
    pub fn junctions(&self) -> Vec<Junction> {
        let total: usize = self.splits.iter().sum();
        (0..total)
            .map(|k| {
                let mut rng = stream(self.seed, k as u64, "junction-set");
                let mut within = |r: [f64; 2]| if r[1] > r[0] { rng.random_range(r[0]..=r[1]) } else { r[0] };
                let (lane_width, sidewalk_width) = (within(self.lane_width), within(self.sidewalk_width));
                let (a, b) = (within(self.building_height), within(self.building_height));
                let arms = if rng.random_bool(self.four_way) { 4 } else { 3 };
                let lanes = rng.random_range(self.lanes[0]..=self.lanes[1]);
                let traffic_lights = rng.random_bool(self.traffic_lights);
                let split = if k < self.splits[0] { "train" } else if k < self.splits[0] + self.splits[1] { "val" } else { "test" };
                let seed = rng.random();
                // Arms near the axes, each turned by the jitter, a 3-way's stem (south) by
                // the skew too; drawn last, so the other parameters keep their draws.
                let mut turn = |most: f64| if most > 0.0 { rng.random_range(-most..=most) } else { 0.0 };
                let axes: &[f64] = if arms == 4 { &[0.0, 90.0, 180.0, 270.0] } else { &[90.0, 180.0, 270.0] };
                let arms_deg = axes.iter().map(|a| a + turn(self.arm_jitter_deg) + if arms == 3 && *a == 180.0 { turn(self.stem_skew_deg) } else { 0.0 }).map(|a| (a * 10.0).round() / 10.0).collect();
                Junction { name: format!("j{k:02}"), split: split.into(), arms, arms_deg, lanes, lane_width, sidewalk_width, building_height: [a.min(b), a.max(b).max(a.min(b) + 3.0).min(300.0)], traffic_lights, seed }
            })
            .collect()
    }
}

/// The base scene text with its `[[junction]]` replaced by `j`'s (the base junction's
/// other keys — materials, lists, light intensity — kept) and the pose set `pose_set`
/// fitted to it: its arms, box edge (the junction box's reach), driving line (the middle of the
/// inner lane), `frames`, `traversals` and `speed` (the share of the drive a traversal's
/// frames cover, `[min, max]`; `[1, 1]` leaves the pose set's own).
pub fn scene_text(base: &str, pose_set: &str, j: &Junction, frames: u32, traversals: u32, speed: [f64; 2]) -> Result<String, String> {
    let mut doc: toml::Table = toml::from_str(base).map_err(|e| e.message().trim().to_string())?;
    let junction = doc.get_mut("junction").and_then(|v| v.as_array_mut()).filter(|a| a.len() == 1).and_then(|a| a[0].as_table_mut()).ok_or("the base scene needs exactly one [[junction]]")?;
    let num = |v: f64| toml::Value::Float((v * 1000.0).round() / 1000.0);
    junction.insert("arms".into(), toml::Value::Integer(i64::from(j.arms)));
    junction.insert("arms_deg".into(), toml::Value::Array(j.arms_deg.iter().map(|a| num(*a)).collect()));
    junction.insert("lanes".into(), toml::Value::Integer(i64::from(j.lanes)));
    junction.insert("lane_width".into(), num(j.lane_width));
    junction.insert("sidewalk_width".into(), num(j.sidewalk_width));
    junction.insert("building_height".into(), toml::Value::Array(j.building_height.iter().map(|h| num(*h)).collect()));
    junction.insert("traffic_lights".into(), toml::Value::Boolean(j.traffic_lights));
    junction.insert("seed".into(), toml::Value::Integer((j.seed >> 1) as i64));
    let sets = doc.get_mut("pose_sets").and_then(|v| v.as_array_mut()).ok_or("the base scene has no [[pose_sets]]")?;
    let set = sets.iter_mut().filter_map(|s| s.as_table_mut()).find(|s| s.get("name").and_then(|n| n.as_str()) == Some(pose_set)).ok_or_else(|| format!("the base scene has no pose set `{pose_set}`"))?;
    if set.get("kind").and_then(|k| k.as_str()) != Some("junction") {
        return Err(format!("pose set `{pose_set}` is not of kind `junction`"));
    }
    set.insert("arms_deg".into(), toml::Value::Array(j.arms_deg.iter().map(|a| num(*a)).collect()));
    set.insert("box_half".into(), num(j.box_half()));
    set.insert("lane_offset".into(), num(j.lane_width / 2.0));
    set.insert("frames".into(), toml::Value::Integer(i64::from(frames)));
    set.insert("traversals".into(), toml::Value::Integer(i64::from(traversals)));
    if speed != [1.0, 1.0] {
        set.insert("speed".into(), toml::Value::Array(speed.iter().map(|v| num(*v)).collect()));
    }
    set.insert("class_by".into(), toml::Value::String("route".into()));
    set.remove("step");
    toml::to_string(&doc).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set() -> JunctionSet {
        toml::from_str("scene = \"x.toml\"\npose_set = \"drives\"\nsplits = [5, 2, 3]\nseed = 4").unwrap()
    }

    #[test]
    fn junctions_are_drawn_per_index_and_split_by_junction() {
        let s = set();
        s.check().unwrap();
        let j = s.junctions();
        assert_eq!(j.len(), 10);
        assert_eq!(j.iter().map(|j| j.split.as_str()).collect::<Vec<_>>(), ["train"; 5].iter().chain(&["val"; 2]).chain(&["test"; 3]).copied().collect::<Vec<_>>());
        // Junction k depends only on (seed, k): a longer set starts with the same ones.
        let longer = JunctionSet { splits: [5, 2, 6], ..s.clone() }.junctions();
        assert_eq!(j[3], longer[3]);
        // Both kinds occur, within the ranges; no two junctions share a builder seed.
        assert!(j.iter().any(|j| j.arms == 3) && j.iter().any(|j| j.arms == 4));
        assert!(j.iter().all(|j| (3.0..=3.6).contains(&j.lane_width) && (1..=2).contains(&j.lanes) && j.building_height[1] >= j.building_height[0] + 3.0 - 1e-9));
        let seeds: std::collections::HashSet<u64> = j.iter().map(|j| j.seed).collect();
        assert_eq!(seeds.len(), 10);
        assert!(JunctionSet { splits: [3, 0, 1], ..s.clone() }.check().is_err());
        assert!(JunctionSet { lane_width: [4.0, 3.0], ..s.clone() }.check().is_err());
        assert!(JunctionSet { arm_jitter_deg: 20.0, ..s.clone() }.check().is_err());
        // Arms turned off the axes within the jitter (and a 3-way's stem within jitter + skew),
        // in compass order; not all at 90°.
        for j in &j {
            let axes: &[f64] = if j.arms == 4 { &[0.0, 90.0, 180.0, 270.0] } else { &[90.0, 180.0, 270.0] };
            for (a, axis) in j.arms_deg.iter().zip(axes) {
                let most = if j.arms == 3 && *axis == 180.0 { 35.0 } else { 10.0 };
                assert!((a - axis).abs() <= most + 0.05, "{}: {:?}", j.name, j.arms_deg);
            }
        }
        assert!(j.iter().any(|j| j.arms_deg.iter().zip([0.0, 90.0, 180.0, 270.0].iter().skip(4 - j.arms as usize)).any(|(a, b)| (a - b).abs() > 3.0)));
        let straight = JunctionSet { arm_jitter_deg: 0.0, stem_skew_deg: 0.0, ..s }.junctions();
        assert!(straight.iter().all(|j| j.arms_deg == if j.arms == 4 { vec![0.0, 90.0, 180.0, 270.0] } else { vec![90.0, 180.0, 270.0] }));
        // The other parameters do not depend on the arm draws.
        assert_eq!((straight[3].lanes, straight[3].seed, straight[3].lane_width), (j[3].lanes, j[3].seed, j[3].lane_width));
    }

    #[test]
    fn a_three_way_junctions_scene_has_its_arms_and_lane_line() {
        let base = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/junction_set.toml")).unwrap();
        let j = Junction { name: "j00".into(), split: "train".into(), arms: 3, arms_deg: vec![90.0, 180.0, 270.0], lanes: 1, lane_width: 3.2, sidewalk_width: 3.0, building_height: [8.0, 20.0], traffic_lights: false, seed: 99 };
        let text = scene_text(&base, "drives", &j, 6, 3, [1.0, 1.0]).unwrap();
        let doc: toml::Table = toml::from_str(&text).unwrap();
        let junction = &doc["junction"].as_array().unwrap()[0];
        assert_eq!((junction["arms"].as_integer(), junction["lanes"].as_integer()), (Some(3), Some(1)));
        // Materials lists of the base junction are kept.
        assert!(junction.get("building_materials").is_some());
        let set = doc["pose_sets"].as_array().unwrap().iter().find(|s| s["name"].as_str() == Some("drives")).unwrap();
        assert_eq!(set["arms_deg"].as_array().unwrap().iter().map(|v| v.as_float().unwrap()).collect::<Vec<_>>(), [90.0, 180.0, 270.0]);
        assert_eq!((set["box_half"].as_float(), set["lane_offset"].as_float(), set["frames"].as_integer(), set["traversals"].as_integer()), (Some(3.2), Some(1.6), Some(6), Some(3)));
        // It loads, and the pose set has 6 routes × 3 traversals of 6 frames.
        let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/junction_set.toml"));
        crate::scene::load_str(&text, path).unwrap();
        let cfg = crate::dataset::config::parse(&text, path).unwrap();
        let drives = cfg.pose_sets.iter().find(|s| s.name == "drives").unwrap();
        assert_eq!((drives.len(), drives.clip_count()), (6 * 3 * 6, Some(18)));
        assert!(scene_text(&base, "nope", &j, 6, 3, [1.0, 1.0]).unwrap_err().contains("no pose set"));
    }

    #[test]
    fn every_drive_of_sixty_drawn_junctions_is_clear_of_geometry() {
        // The set's arms are turned off the axes, so each junction's drives (fitted by
        // `scene_text`) must still stay on the road: no camera within the pose set's
        // clearance of a building, pole, tree, car or traffic light.
        let base = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/junction_set.toml")).unwrap();
        let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/junction_set.toml"));
        let s = JunctionSet { splits: [40, 10, 10], lanes: [1, 3], ..set() };
        for j in s.junctions() {
            let text = scene_text(&base, "drives", &j, 12, 2, [0.6, 1.0]).unwrap();
            let scene = crate::scene::load_str(&text, path).unwrap_or_else(|e| panic!("{}: {e}", j.name));
            let collider = crate::dataset::collide::Collider::new(&scene);
            let cfg = crate::dataset::config::parse(&text, path).unwrap();
            let drives = cfg.pose_sets.iter().find(|s| s.name == "drives").unwrap();
            for i in 0..drives.len() {
                drives.frame(3, i, &collider).unwrap_or_else(|e| panic!("{} {:?}: {e}", j.name, j.arms_deg));
            }
        }
    }

    #[test]
    fn a_traversals_speed_is_the_share_of_the_drive_its_frames_cover() {
        let base = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/junction_set.toml")).unwrap();
        let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/junction_set.toml"));
        let j = Junction { name: "j00".into(), split: "train".into(), arms: 3, arms_deg: vec![90.0, 180.0, 270.0], lanes: 1, lane_width: 3.2, sidewalk_width: 3.0, building_height: [8.0, 20.0], traffic_lights: false, seed: 99 };
        // The metres along the drive of each frame, per clip, and each clip's speed.
        let along = |speed: [f64; 2]| {
            let text = scene_text(&base, "drives", &j, 5, 2, speed).unwrap();
            let scene = crate::scene::load_str(&text, path).unwrap();
            let collider = crate::dataset::collide::Collider::new(&scene);
            let cfg = crate::dataset::config::parse(&text, path).unwrap();
            let drives = cfg.pose_sets.into_iter().find(|s| s.name == "drives").unwrap();
            let mut clips: Vec<(Vec<f64>, f64)> = Vec::new();
            for i in 0..drives.len() {
                let f = drives.frame(3, i, &collider).unwrap();
                let (s, v) = (f.drawn["s"].as_f64().unwrap(), f.drawn["speed"].as_f64().unwrap());
                if f.clip.as_ref().unwrap().index == 0 {
                    clips.push((Vec::new(), v));
                }
                let last = clips.last_mut().unwrap();
                assert_eq!(last.1, v, "one speed per traversal");
                last.0.push(s);
            }
            clips
        };
        let (full, half) = (along([1.0, 1.0]), along([0.5, 0.5]));
        for ((f, _), (h, v)) in full.iter().zip(&half) {
            // Full speed: the whole drive, 0 to L; half: the middle half, L/4 to 3L/4, evenly.
            let l = f[4];
            assert!(f[0].abs() < 1e-4 && *v == 0.5);
            for (k, s) in h.iter().enumerate() {
                assert!((s - (l / 4.0 + l / 2.0 * k as f64 / 4.0)).abs() < 1e-3, "frame {k}: {s} of {l}");
            }
        }
        let drawn = along([0.4, 1.0]);
        assert!(drawn.iter().all(|(_, v)| (0.4..=1.0).contains(v)) && drawn.iter().any(|(_, v)| (v - drawn[0].1).abs() > 0.05));
        // A speed range needs `frames`: with `step` the number of frames would vary.
        let text = base.replace("frames = 8", "step = 2.0\nspeed = [0.5, 1.0]");
        assert!(crate::dataset::config::parse(&text, path).unwrap_err().to_string().contains("needs `frames`"));
    }
}
