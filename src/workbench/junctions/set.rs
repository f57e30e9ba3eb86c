//! A junction *set*: `count` distinct junctions drawn from one seed — 3- or 4-way, lanes,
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

    /// The arms' directions in the pose set's convention (degrees, 0 = north = −Z):
    /// the builder's arms run along ±X and +Z, and −Z too when 4-way.
    pub fn arms_deg(&self) -> Vec<f64> {
        if self.arms == 4 { vec![0.0, 90.0, 180.0, 270.0] } else { vec![90.0, 180.0, 270.0] }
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
                Junction { name: format!("j{k:02}"), split: split.into(), arms, lanes, lane_width, sidewalk_width, building_height: [a.min(b), a.max(b).max(a.min(b) + 3.0).min(300.0)], traffic_lights, seed: rng.random() }
            })
            .collect()
    }
}

/// The base scene text with its `[[junction]]` replaced by `j`'s (the base junction's
/// other keys — materials, lists, light intensity — kept) and the pose set `pose_set`
/// fitted to it: its arms, box edge (the road half-width), driving line (the middle of the
/// inner lane), and `frames` and `traversals`.
pub fn scene_text(base: &str, pose_set: &str, j: &Junction, frames: u32, traversals: u32) -> Result<String, String> {
    let mut doc: toml::Table = toml::from_str(base).map_err(|e| e.message().trim().to_string())?;
    let junction = doc.get_mut("junction").and_then(|v| v.as_array_mut()).filter(|a| a.len() == 1).and_then(|a| a[0].as_table_mut()).ok_or("the base scene needs exactly one [[junction]]")?;
    let num = |v: f64| toml::Value::Float((v * 1000.0).round() / 1000.0);
    junction.insert("arms".into(), toml::Value::Integer(i64::from(j.arms)));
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
    set.insert("arms_deg".into(), toml::Value::Array(j.arms_deg().into_iter().map(num).collect()));
    set.insert("box_half".into(), num(j.half_width()));
    set.insert("lane_offset".into(), num(j.lane_width / 2.0));
    set.insert("frames".into(), toml::Value::Integer(i64::from(frames)));
    set.insert("traversals".into(), toml::Value::Integer(i64::from(traversals)));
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
        assert!(JunctionSet { lane_width: [4.0, 3.0], ..s }.check().is_err());
    }

    #[test]
    fn a_three_way_junctions_scene_has_its_arms_and_lane_line() {
        let base = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/junction_set.toml")).unwrap();
        let j = Junction { name: "j00".into(), split: "train".into(), arms: 3, lanes: 1, lane_width: 3.2, sidewalk_width: 3.0, building_height: [8.0, 20.0], traffic_lights: false, seed: 99 };
        let text = scene_text(&base, "drives", &j, 6, 3).unwrap();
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
        assert!(scene_text(&base, "nope", &j, 6, 3).unwrap_err().contains("no pose set"));
    }
}
