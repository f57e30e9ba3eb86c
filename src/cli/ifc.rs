//! `simgap ifc info`: what an IFC building model holds, and what of it meshes.

use crate::scene::ifc;
use anyhow::Result;
use clap::Subcommand;
use std::path::PathBuf;

/// `simgap ifc ...`.
#[derive(Debug, Subcommand)]
pub enum IfcAction {
    /// Print an IFC file's schema, storeys, building elements per class, spaces (names and
    /// floor areas), material names (for `[ifc.materials]`) and, per class, the elements
    /// that give no geometry and why.
    Info {
        /// The IFC file (STEP, IFC2x3 or IFC4).
        file: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
}

/// Runs `simgap ifc ...`.
pub fn run(action: IfcAction) -> Result<()> {
    match action {
        IfcAction::Info { file, json } => {
            let started = std::time::Instant::now();
            let model = ifc::read(&file, &ifc::Filter::default())?;
            let info = &model.info;
            if json {
                let skipped: Vec<_> = model.skipped.iter().map(|(class, (n, why))| serde_json::json!({"class": class, "count": n, "reason": why})).collect();
                let triangles: usize = model.products.iter().map(|p| p.triangle_count()).sum();
                println!("{}", serde_json::to_string_pretty(&serde_json::json!({"info": info, "meshed": model.products.len(), "triangles": triangles, "no_geometry": skipped}))?);
                return Ok(());
            }
            println!("{}: {}, {} entities, length unit {} m", file.display(), info.schema, info.entities, info.unit_scale);
            println!("storeys ({}):", info.storeys.len());
            for s in &info.storeys {
                println!("  {:<24} elevation {:>8.3} m", s.name, s.elevation_m);
            }
            println!("building elements ({} classes):", info.products.len());
            for (class, n) in &info.products {
                let meshed = model.products.iter().filter(|p| &p.ifc_class == class).count();
                let triangles: usize = model.products.iter().filter(|p| &p.ifc_class == class).map(|p| p.triangle_count()).sum();
                println!("  {class:<28} {n:>5}, {meshed:>5} meshed, {triangles:>8} triangles");
            }
            println!("spaces ({}):", info.spaces.len());
            for s in &info.spaces {
                let area = s.area_m2.map_or("—".into(), |a| format!("{a:>7.1} m²"));
                let centre = s.floor_centre.map_or(String::new(), |c| format!("  floor centre ({:.2}, {:.2}, {:.2})", c[0], c[1], c[2]));
                println!("  #{:<7} {:<10} {:<28} {:<12} {area}{centre}", s.id, s.name, s.long_name, s.storey.as_deref().unwrap_or("—"));
            }
            println!("materials ({}; IfcMaterial name: building elements whose main material it is):", info.materials.len());
            for (name, n) in &info.materials {
                println!("  {name:<48} {n:>5}");
            }
            if !model.skipped.is_empty() {
                println!("not meshed:");
                for (class, (n, why)) in &model.skipped {
                    println!("  {class}: {n} ({why})");
                }
            }
            println!("read and meshed in {:.2} s", started.elapsed().as_secs_f64());
            Ok(())
        }
    }
}
