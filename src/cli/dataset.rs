//! `simgap render` (training sets) and `simgap merge` (joining shards).

use crate::dataset::{self, config, Extras, Format, Job, Shard};
use crate::scene;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};

/// `simgap render` flags.
#[derive(Debug, Args)]
pub struct RenderArgs {
    /// The scene file.
    pub scene: PathBuf,
    /// Pose set: a name from the scene file, a TOML file of `[[pose_sets]]`, or
    /// `FILE#NAME`; default: the scene's first pose set.
    #[arg(long)]
    pub poses: Option<String>,
    /// Randomisation profile: a name from the scene file, a TOML file of
    /// `[[randomization]]`, `FILE#NAME`, or `none`; default: the scene's first profile.
    #[arg(long)]
    pub profile: Option<String>,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Frames per class (target and path pose sets).
    #[arg(long)]
    pub per_class: Option<u64>,
    /// Image size `WxH` (the camera's field of view is kept).
    #[arg(long, value_parser = parse_size)]
    pub size: Option<(u32, u32)>,
    /// Dataset seed: frame i depends only on (seed, i).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Render shard `i/N` of the frames, or `auto` (Kubernetes Indexed Job or Slurm array
    /// environment); a sharded run writes into `OUT/shard-IIII-of-NNNN`.
    #[arg(long)]
    pub shard: Option<String>,
    /// Output layout.
    #[arg(long, value_enum, default_value_t = FormatArg::Folder)]
    pub format: FormatArg,
    /// Keep the complete frames already in OUT and render the rest.
    #[arg(long)]
    pub resume: bool,
    /// Render workers, each with its own device.
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Outputs besides RGB, comma-separated: depth, normals, masks, coco (COCO instance
    /// annotations made from the masks, `coco/instances_<split>.json`; needs masks:
    /// `--with masks,coco`).
    #[arg(long = "with", value_delimiter = ',')]
    pub with: Vec<String>,
    /// Train, val and test fractions.
    #[arg(long, value_delimiter = ',', default_values_t = [0.8, 0.1, 0.1])]
    pub splits: Vec<f32>,
    /// Anti-alias RGB with this many samples (1 or 4).
    #[arg(long, default_value_t = 1, value_parser = super::parse_msaa)]
    pub msaa: u32,
    /// Largest webdataset tar shard in bytes.
    #[arg(long, default_value_t = dataset::run::DEFAULT_TAR_BYTES)]
    pub tar_bytes: u64,
}

/// `--format`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum FormatArg {
    /// `images/<class>/<frame>.png` and friends.
    Folder,
    /// Tar shards for the Python `webdataset` package.
    Webdataset,
}

/// Parses `WxH`.
pub fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(|| format!("`{s}`: expected WxH, e.g. 256x256"))?;
    let (w, h) = (w.trim().parse::<u32>().map_err(|_| format!("`{w}` is not a width"))?, h.trim().parse::<u32>().map_err(|_| format!("`{h}` is not a height"))?);
    if !(8..=4096).contains(&w) || !(8..=4096).contains(&h) {
        return Err(format!("{w}x{h}: each side must be 8 to 4096 pixels"));
    }
    Ok((w, h))
}

/// Splits `FILE#NAME` / `FILE` / `NAME` into the config file to read and the name wanted.
fn source<'a>(arg: Option<&'a str>, scene: &'a Path) -> (PathBuf, Option<&'a str>) {
    match arg {
        None => (scene.to_path_buf(), None),
        Some(a) => match a.split_once('#') {
            Some((file, name)) => (PathBuf::from(file), Some(name)),
            None if a.ends_with(".toml") || Path::new(a).is_file() => (PathBuf::from(a), None),
            None => (scene.to_path_buf(), Some(a)),
        },
    }
}

/// Runs `simgap render`.
pub fn render(args: RenderArgs, adapter: Option<String>) -> Result<()> {
    let scene_text = std::fs::read_to_string(&args.scene).with_context(|| format!("{}: cannot read scene file", args.scene.display()))?;
    let scene = scene::load(&args.scene)?;
    let (pose_file, pose_name) = source(args.poses.as_deref(), &args.scene);
    let pose_config = config::load(&pose_file)?;
    let mut pose_set = config::pick(&pose_config.pose_sets, |s| &s.name, pose_name, "pose set ([[pose_sets]])", &pose_file)?.clone();
    if let Some(n) = args.per_class {
        pose_set = pose_set.with_per_class(n).map_err(anyhow::Error::msg)?;
    }
    let profile = match args.profile.as_deref() {
        Some("none") => None,
        arg => {
            let (file, name) = source(arg, &args.scene);
            let c = config::load(&file)?;
            if name.is_none() && c.profiles.is_empty() && arg.is_none() {
                None
            } else {
                Some(config::pick(&c.profiles, |p| &p.name, name, "randomisation profile ([[randomization]])", &file)?.clone())
            }
        }
    };
    let shard = match args.shard.as_deref() {
        None => Shard::ALL,
        Some("auto") => Shard::from_env(|k| std::env::var(k).ok()).map_err(anyhow::Error::msg)?,
        Some(s) => Shard::parse(s).map_err(anyhow::Error::msg)?,
    };
    let mut extras = Extras::default();
    for w in &args.with {
        match w.trim() {
            "depth" => extras.depth = true,
            "normals" => extras.normals = true,
            "masks" => extras.masks = true,
            "coco" => extras.coco = true,
            "" => {}
            other => bail!("--with {other}: expected depth, normals, masks or coco"),
        }
    }
    if extras.coco && !extras.masks {
        bail!("--with coco: COCO annotations are made from the instance and semantic masks; ask for them too (--with masks,coco)");
    }
    let splits: [f32; 3] = args.splits.as_slice().try_into().map_err(|_| anyhow::anyhow!("--splits takes three fractions (train,val,test), got {}", args.splits.len()))?;
    if splits.iter().any(|f| !(0.0..=1.0).contains(f)) || (splits.iter().sum::<f32>() - 1.0).abs() > 1e-3 {
        bail!("--splits {splits:?}: three fractions in [0, 1] that sum to 1");
    }
    if args.jobs == 0 || args.jobs > 64 {
        bail!("--jobs {}: between 1 and 64", args.jobs);
    }
    if args.tar_bytes < 1 << 16 {
        bail!("--tar-bytes {}: at least 65536", args.tar_bytes);
    }
    let format = match args.format {
        FormatArg::Folder => Format::Folder,
        FormatArg::Webdataset => Format::Webdataset,
    };
    let total = shard.range(pose_set.len());
    eprintln!("pose set `{}`: {} frames in {} classes; this run: frames {}..{}{}", pose_set.name, pose_set.len(), pose_set.classes().len(), total.start, total.end, profile.as_ref().map_or(String::new(), |p| format!("; profile `{}`", p.name)));
    let bar = indicatif::ProgressBar::new(total.end - total.start);
    bar.set_style(indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames  {per_sec}  ETA {eta}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
    let job = Job { scene, scene_text: &scene_text, pose_set, profile, seed: args.seed, size: args.size, extras, format, splits, shard, resume: args.resume, jobs: args.jobs, msaa: args.msaa, max_tar_bytes: args.tar_bytes, adapter, out: args.out.clone() };
    let outcome = dataset::render(job, |done, _| bar.set_position(done)).with_context(|| format!("rendering into {}", args.out.display()))?;
    bar.finish_and_clear();
    eprintln!("adapter: {}", outcome.adapter);
    let fps = outcome.rendered as f64 / outcome.seconds.max(1e-9);
    println!("{}: {} frames rendered ({} kept from before) in {:.1} s, {fps:.1} frames/s", outcome.dir.display(), outcome.rendered, outcome.kept, outcome.seconds);
    println!("  classes: {}", outcome.counts.per_class.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", "));
    println!("  splits:  {}", outcome.counts.per_split.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", "));
    if !outcome.coco.is_empty() {
        println!("  coco:    {}", outcome.coco.iter().map(|c| format!("{} ({} images, {} annotations)", c.path, c.images, c.annotations)).collect::<Vec<_>>().join(", "));
    }
    Ok(())
}

/// Runs `simgap merge`.
pub fn merge(dirs: &[PathBuf], out: &Path) -> Result<()> {
    let counts = dataset::merge::merge(dirs, out).with_context(|| format!("merging into {}", out.display()))?;
    println!("{}: {} frames from {} folders", out.display(), counts.frames, dirs.len());
    Ok(())
}
