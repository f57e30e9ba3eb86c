//! How an IFC file says its elements look: surface styles (`IfcStyledItem` on a
//! representation item, or on an `IfcMaterial` through its
//! `IfcMaterialDefinitionRepresentation`) and material names (`IfcRelAssociatesMaterial`
//! on the element or its type, through layer sets, lists, constituent and profile sets).

use super::{Index, SceneError};
use glam::Vec3;
use ifc_lite_core::{DecodedEntity, EntityDecoder};
use rustc_hash::FxHashMap;
use std::collections::HashMap;
use std::path::Path;

/// A surface style of the file (`IfcSurfaceStyleRendering` / `IfcSurfaceStyleShading`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Style {
    /// `SurfaceColour`, converted from sRGB to linear.
    pub color: Vec3,
    /// 1 − `Transparency`.
    pub opacity: f32,
}

/// Representation item id → its surface style, from every `IfcStyledItem` of the file.
pub(super) fn styles(path: &Path, index: &Index, decoder: &mut EntityDecoder) -> Result<HashMap<u32, Style>, SceneError> {
    let mut out = HashMap::new();
    for item in index.decode_all(path, decoder, "IFCSTYLEDITEM")? {
        let Some(target) = item.get_ref(0) else { continue };
        if let Some(style) = item.get_refs(1).unwrap_or_default().into_iter().find_map(|r| surface_style(decoder, r, 0)) {
            out.entry(target).or_insert(style);
        }
    }
    Ok(out)
}

/// The style of an element's first styled representation item: its product shape's
/// representations, their items, mapped items' source representations (bounded walk).
pub(super) fn element_style(e: &DecodedEntity, decoder: &mut EntityDecoder, styles: &HashMap<u32, Style>) -> Option<Style> {
    let shape = decoder.decode_by_id(e.get_ref(6)?).ok()?;
    let mut todo: Vec<u32> = shape.get_refs(2).unwrap_or_default();
    for _ in 0..256 {
        let id = todo.pop()?;
        if let Some(s) = styles.get(&id) {
            return Some(*s);
        }
        let Ok(item) = decoder.decode_by_id(id) else { continue };
        match item.ifc_type.name().to_ascii_uppercase().as_str() {
            "IFCSHAPEREPRESENTATION" => todo.extend(item.get_refs(3).unwrap_or_default()),
            "IFCMAPPEDITEM" => todo.extend(item.get_ref(0)),
            "IFCREPRESENTATIONMAP" => todo.extend(item.get_ref(1)),
            _ => {}
        }
    }
    None
}

/// The colour of a presentation style assignment, surface style, or its rendering/shading.
fn surface_style(decoder: &mut EntityDecoder, id: u32, depth: usize) -> Option<Style> {
    if depth > 4 {
        return None;
    }
    let e = decoder.decode_by_id(id).ok()?;
    let kind = e.ifc_type.name().to_ascii_uppercase();
    match kind.as_str() {
        "IFCPRESENTATIONSTYLEASSIGNMENT" => e.get_refs(0)?.into_iter().find_map(|r| surface_style(decoder, r, depth + 1)),
        "IFCSURFACESTYLE" => e.get_refs(2)?.into_iter().find_map(|r| surface_style(decoder, r, depth + 1)),
        "IFCSURFACESTYLERENDERING" | "IFCSURFACESTYLESHADING" => {
            let colour = decoder.decode_by_id(e.get_ref(0)?).ok()?;
            let c = |i: usize| colour.get(i).and_then(|a| a.as_float()).filter(|v| v.is_finite()).map(|v| crate::scene::color::srgb_to_linear(v.clamp(0.0, 1.0) as f32));
            let transparency = e.get(1).and_then(|a| a.as_float()).filter(|v| v.is_finite()).unwrap_or(0.0) as f32;
            Some(Style { color: Vec3::new(c(1)?, c(2)?, c(3)?), opacity: (1.0 - transparency).clamp(0.01, 1.0) })
        }
        _ => None,
    }
}

/// An `IfcMaterial`: its name and the surface style its definition representation gives it.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Material {
    /// `Name`.
    pub name: String,
    /// The style of its `IfcMaterialDefinitionRepresentation`, if any.
    pub style: Option<Style>,
}

/// The file's materials, and the one that stands for each element or type.
#[derive(Debug, Default)]
pub(super) struct Materials {
    /// `IfcMaterial` id → name and style.
    pub by_id: FxHashMap<u32, Material>,
    /// Element (or element type) id → the id of its main material: the first layer of a
    /// layer set, the first material of a list, constituent or profile set.
    pub of: FxHashMap<u32, u32>,
}

impl Materials {
    /// Reads every `IfcMaterial`, its styles, and every material association (an
    /// occurrence without its own takes its type's, through `IfcRelDefinesByType`).
    pub fn read(path: &Path, index: &Index, decoder: &mut EntityDecoder) -> Result<Self, SceneError> {
        let mut out = Materials::default();
        for m in index.decode_all(path, decoder, "IFCMATERIAL")? {
            out.by_id.insert(m.id, Material { name: super::string(&m, 0), style: None });
        }
        for rep in index.decode_all(path, decoder, "IFCMATERIALDEFINITIONREPRESENTATION")? {
            let Some(material) = rep.get_ref(3) else { continue };
            let style = rep.get_refs(2).unwrap_or_default().into_iter().find_map(|r| {
                let styled = decoder.decode_by_id(r).ok()?;
                styled.get_refs(3)?.into_iter().find_map(|item| {
                    let item = decoder.decode_by_id(item).ok()?;
                    item.get_refs(1)?.into_iter().find_map(|s| surface_style(decoder, s, 0))
                })
            });
            if let (Some(m), Some(style)) = (out.by_id.get_mut(&material), style) {
                m.style.get_or_insert(style);
            }
        }
        for rel in index.decode_all(path, decoder, "IFCRELASSOCIATESMATERIAL")? {
            let Some(material) = rel.get_ref(5).and_then(|r| main_material(decoder, r, 0)) else { continue };
            for object in rel.get_refs(4).unwrap_or_default() {
                out.of.entry(object).or_insert(material);
            }
        }
        for rel in index.decode_all(path, decoder, "IFCRELDEFINESBYTYPE")? {
            let Some(material) = rel.get_ref(5).and_then(|t| out.of.get(&t).copied()) else { continue };
            for object in rel.get_refs(4).unwrap_or_default() {
                out.of.entry(object).or_insert(material);
            }
        }
        Ok(out)
    }

    /// The main material of element `id`.
    pub fn of_element(&self, id: u32) -> Option<&Material> {
        self.of.get(&id).and_then(|m| self.by_id.get(m))
    }
}

/// The `IfcMaterial` that stands for a material select (bounded walk): itself; the first
/// layer of a layer set (usage) — its face on the reference side, what one sees of a wall
/// finished in plaster over a concrete core; the first of a list, constituent set or
/// profile set.
fn main_material(decoder: &mut EntityDecoder, id: u32, depth: usize) -> Option<u32> {
    if depth > 4 {
        return None;
    }
    let e = decoder.decode_by_id(id).ok()?;
    match e.ifc_type.name().to_ascii_uppercase().as_str() {
        "IFCMATERIAL" => Some(id),
        "IFCMATERIALLAYERSETUSAGE" | "IFCMATERIALPROFILESETUSAGE" => main_material(decoder, e.get_ref(0)?, depth + 1),
        "IFCMATERIALLAYERSET" | "IFCMATERIALLIST" => main_material(decoder, *e.get_refs(0)?.first()?, depth + 1),
        "IFCMATERIALLAYER" => main_material(decoder, e.get_ref(0)?, depth + 1),
        "IFCMATERIALCONSTITUENTSET" | "IFCMATERIALPROFILESET" => main_material(decoder, *e.get_refs(2)?.first()?, depth + 1),
        "IFCMATERIALCONSTITUENT" | "IFCMATERIALPROFILE" => main_material(decoder, e.get_ref(2)?, depth + 1),
        _ => None,
    }
}
