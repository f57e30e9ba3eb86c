//! Every WGSL source of the renderer parses and validates with naga.

#[test]
fn every_shader_parses_and_validates() {
    assert!(!simgap::render::SHADERS.is_empty());
    for (name, source) in simgap::render::SHADERS {
        let module = naga::front::wgsl::parse_str(source).unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(source)));
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all())
            .validate(&module)
            .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(source)));
        assert!(!module.entry_points.is_empty(), "{name} has no entry point");
    }
}

#[test]
fn every_file_in_shaders_is_known_to_the_renderer() {
    let dir = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders"));
    for entry in std::fs::read_dir(dir).unwrap() {
        let name = entry.unwrap().file_name().into_string().unwrap();
        let used = name == "common.wgsl" || simgap::render::SHADERS.iter().any(|(n, _)| *n == name);
        assert!(used, "shaders/{name} is not in render::SHADERS");
    }
}
