//! The restricted PyTorch checkpoint reader (`model::pickle`): real torch.save files of
//! both layouts (tests/assets/pickles, written by make.py there) read back exactly,
//! hand-made pickles of every kind, malicious ones refused with the global named and
//! nothing executed, and corrupt, truncated or oversized input answered with errors,
//! never a panic or a large allocation.

use candle_core::{DType, Device, Tensor};
use simgap::model::pickle::{parse_state_dict, read_state_dict};
use std::io::Write;
use std::path::{Path, PathBuf};

const WRAPPERS: [&str; 3] = ["state_dict", "model", "module"];

fn asset(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/assets/pickles").join(name)
}

fn parse(bytes: &[u8]) -> Result<Vec<(String, Tensor)>, String> {
    parse_state_dict(bytes, "test.pth", &WRAPPERS, &Device::Cpu).map_err(|e| e.to_string())
}

fn f32s(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn i64s(t: &Tensor) -> Vec<i64> {
    assert_eq!(t.dtype(), DType::I64);
    t.flatten_all().unwrap().to_vec1::<i64>().unwrap()
}

/// A pickle builder (protocol 2 opcodes unless written by hand).
#[derive(Default)]
struct P(Vec<u8>);

impl P {
    fn new() -> Self {
        P(vec![0x80, 2])
    }
    fn raw(&mut self, b: &[u8]) -> &mut Self {
        self.0.extend_from_slice(b);
        self
    }
    fn s(&mut self, s: &str) -> &mut Self {
        self.raw(b"X").raw(&(s.len() as u32).to_le_bytes()).raw(s.as_bytes())
    }
    fn int(&mut self, v: i32) -> &mut Self {
        self.raw(b"J").raw(&v.to_le_bytes())
    }
    fn global(&mut self, module: &str, name: &str) -> &mut Self {
        self.raw(format!("c{module}\n{name}\n").as_bytes())
    }
    fn ints(&mut self, v: &[i64]) -> &mut Self {
        self.raw(b"(");
        for &x in v {
            self.raw(b"\x8a\x08").raw(&x.to_le_bytes());
        }
        self.raw(b"t")
    }
    fn ordered_dict(&mut self) -> &mut Self {
        self.global("collections", "OrderedDict").raw(b")R")
    }
    /// `_rebuild_tensor_v2(('storage', torch.<kind>, key, 'cpu', numel[, None]), offset, size, stride, False, OrderedDict())`.
    #[allow(clippy::too_many_arguments)] // the rebuild call's own arguments, spelled out
    fn tensor(&mut self, kind: &str, key: &str, numel: i32, offset: i32, size: &[i64], stride: &[i64], legacy: bool) -> &mut Self {
        self.global("torch._utils", "_rebuild_tensor_v2").raw(b"((").s("storage").global("torch", kind).s(key).s("cpu").int(numel);
        if legacy {
            self.raw(b"N");
        }
        self.raw(b"tQ").int(offset).ints(size).ints(stride).raw(b"\x89").ordered_dict().raw(b"tR")
    }
    fn stop(&mut self) -> Vec<u8> {
        self.raw(b".");
        std::mem::take(&mut self.0)
    }
}

/// A legacy-layout file: the magic number, protocol version, sys_info, `object`, the
/// storage key list, then each storage as a count header and its bytes.
fn legacy(object: &[u8], storages: &[(&str, i64, &[u8])]) -> Vec<u8> {
    let mut f = vec![0x80, 2, 0x8a, 10];
    f.extend_from_slice(&0x1950a86a20f9469cfc6c_u128.to_le_bytes()[..10]);
    f.push(b'.');
    f.extend_from_slice(b"\x80\x02M\xe9\x03.");
    f.extend(P::new().raw(b"}").s("protocol_version").raw(b"M\xe9\x03s").s("little_endian").raw(b"\x88s").stop());
    f.extend_from_slice(object);
    let mut keys = P::new();
    keys.raw(b"](");
    for (k, _, _) in storages {
        keys.s(k);
    }
    f.extend(keys.raw(b"e").stop());
    for (_, count, bytes) in storages {
        f.extend_from_slice(&count.to_le_bytes());
        f.extend_from_slice(bytes);
    }
    f
}

/// A zip-layout file under `prefix/`.
fn zip(prefix: &str, pkl: &[u8], storages: &[(&str, &[u8])]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    w.start_file(format!("{prefix}/data.pkl"), opts).unwrap();
    w.write_all(pkl).unwrap();
    w.start_file(format!("{prefix}/byteorder"), opts).unwrap();
    w.write_all(b"little").unwrap();
    for (k, b) in storages {
        w.start_file(format!("{prefix}/data/{k}"), opts).unwrap();
        w.write_all(b).unwrap();
    }
    w.finish().unwrap().into_inner()
}

fn le_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The object of the hand-made files: OrderedDict(w = storage "0" (2, 3) read transposed,
/// n = an i64 scalar from storage "1").
fn two_tensors(legacy: bool) -> Vec<u8> {
    P::new().ordered_dict().raw(b"(").s("w").tensor("FloatStorage", "0", 6, 0, &[3, 2], &[1, 3], legacy).s("n").tensor("LongStorage", "1", 1, 0, &[], &[], legacy).raw(b"u").stop()
}

fn check_two_tensors(got: &[(String, Tensor)]) {
    assert_eq!(got.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>(), ["w", "n"]);
    assert_eq!((got[0].1.dims(), got[0].1.dtype()), (&[3, 2][..], DType::F32));
    assert_eq!(f32s(&got[0].1), [0.0, 3.0, 1.0, 4.0, 2.0, 5.0]);
    assert_eq!((got[1].1.dims(), i64s(&got[1].1)), (&[][..], vec![-42]));
}

fn legacy_two_tensors() -> Vec<u8> {
    legacy(&two_tensors(true), &[("0", 6, &le_f32(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0])), ("1", 1, &(-42i64).to_le_bytes())])
}

fn zip_two_tensors() -> Vec<u8> {
    zip("mystem", &two_tensors(false), &[("0", &le_f32(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0])), ("1", &(-42i64).to_le_bytes())])
}

/// The state dict make.py writes.
fn check_torch_file(got: &[(String, Tensor)]) {
    let names: Vec<&str> = got.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["t", "steps", "slice", "expanded", "half", "bf", "double", "mask", "i32", "i16", "i8", "u8", "p", "block.w"]);
    let t = |n: &str| &got.iter().find(|(k, _)| k == n).unwrap().1;
    assert_eq!(t("t").dims(), [3, 2]);
    assert_eq!(f32s(t("t")), [0.0, 3.0, 1.0, 4.0, 2.0, 5.0]);
    assert_eq!((t("steps").dims(), i64s(t("steps"))), (&[][..], vec![7]));
    assert_eq!(f32s(t("slice")), [2.0, 4.0, 6.0]);
    assert_eq!(f32s(t("expanded")), [5.0; 3]);
    assert_eq!((t("half").dtype(), f32s(t("half"))), (DType::F16, vec![1.5, -2.0]));
    assert_eq!((t("bf").dtype(), f32s(t("bf"))), (DType::BF16, vec![0.5, 3.0]));
    assert_eq!(t("double").dtype(), DType::F64);
    assert_eq!(t("double").to_vec1::<f64>().unwrap(), [1e-300, 2.0]);
    assert_eq!((t("mask").dtype(), t("mask").to_vec1::<u8>().unwrap()), (DType::U8, vec![1, 0, 1]));
    assert_eq!(i64s(t("i32")), [-3, 4]);
    assert_eq!(i64s(t("i16")), [-300, 5]);
    assert_eq!(i64s(t("i8")), [-1, 2]);
    assert_eq!(t("u8").to_vec1::<u8>().unwrap(), [0, 255]);
    assert_eq!(f32s(t("p")), [0.25, 0.25]);
    assert_eq!((t("block.w").dims(), f32s(t("block.w"))), (&[1, 2][..], vec![1.0, 2.0]));
}

#[test]
fn torch_zip_checkpoints_read_back_exactly() {
    for f in ["zip.pth", "zip_p4.pth"] {
        let got = read_state_dict(&asset(f), &WRAPPERS, &Device::Cpu).unwrap_or_else(|e| panic!("{f}: {e}"));
        check_torch_file(&got);
    }
}

#[test]
fn torch_legacy_checkpoint_reads_back_exactly() {
    check_torch_file(&read_state_dict(&asset("legacy.pth"), &WRAPPERS, &Device::Cpu).unwrap());
}

#[test]
fn the_torch_files_read_through_weights_read() {
    for f in ["zip.pth", "legacy.pth"] {
        let got = simgap::model::weights::read(&asset(f), &Device::Cpu).unwrap();
        assert_eq!(got.len(), 14);
        assert_eq!(f32s(&got["t"]), [0.0, 3.0, 1.0, 4.0, 2.0, 5.0]);
    }
}

#[test]
fn hand_made_legacy_file_reads_back_exactly() {
    check_two_tensors(&parse(&legacy_two_tensors()).unwrap());
}

#[test]
fn hand_made_zip_file_reads_back_exactly() {
    check_two_tensors(&parse(&zip_two_tensors()).unwrap());
}

#[test]
fn wrappers_nested_dicts_and_non_tensor_values() {
    let sd = |p: &mut P| {
        p.raw(b"}(").s("a").tensor("FloatStorage", "0", 2, 0, &[2], &[1], false).s("epoch").int(3).s("inner").raw(b"}").s("b").tensor("FloatStorage", "0", 2, 1, &[1], &[1], false).raw(b"su");
    };
    let storage = le_f32(&[1.0, 2.0]);
    // Under "model", beside an epoch count; another key's dict of tensors is not chosen.
    let mut p = P::new();
    p.raw(b"}(").s("epoch").int(3).s("ema").raw(b"}").s("x").tensor("FloatStorage", "0", 2, 0, &[2], &[1], false).raw(b"s").s("model");
    sd(&mut p);
    let got = parse(&zip("archive", &p.raw(b"u").stop(), &[("0", &storage)])).unwrap();
    assert_eq!(got.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>(), ["a", "inner.b"]);
    assert_eq!(f32s(&got[1].1), [2.0]);
    // No state dict anywhere: nothing (weights::read then says so).
    let got = parse(&zip("archive", &P::new().raw(b"}(").s("epoch").int(3).s("lr").raw(b"G?\xb9\x99\x99\x99\x99\x99\x9au").stop(), &[])).unwrap();
    assert!(got.is_empty());
    let got = parse(&zip("archive", &P::new().raw(b"](K\x01K\x02e").stop(), &[])).unwrap();
    assert!(got.is_empty());
    // A later duplicate key wins.
    let mut p = P::new();
    p.raw(b"}(").s("a").int(1).s("a").tensor("FloatStorage", "0", 2, 0, &[2], &[1], false).raw(b"u");
    let got = parse(&zip("archive", &p.stop(), &[("0", &storage)])).unwrap();
    assert_eq!((got.len(), f32s(&got[0].1)), (1, vec![1.0, 2.0]));
}

#[test]
fn legacy_storage_views_are_supported() {
    // Storage "v" is elements [offset, offset + 3) of root storage "0" (very old files'
    // view_metadata), the tensor (2,) at `at` in it.
    let view = |offset: i32, at: i32| {
        let mut p = P::new();
        p.raw(b"}")
            .s("w")
            .global("torch._utils", "_rebuild_tensor")
            .raw(b"((")
            .s("storage")
            .global("torch", "FloatStorage")
            .s("0")
            .s("cpu")
            .int(6)
            .raw(b"(")
            .s("v")
            .int(offset)
            .int(3)
            .raw(b"ttQ")
            .int(at)
            .ints(&[2])
            .ints(&[1])
            .raw(b"tRs");
        p.stop()
    };
    let got = parse(&legacy(&view(2, 1), &[("0", 6, &le_f32(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]))])).unwrap();
    assert_eq!(f32s(&got[0].1), [3.0, 4.0]);
    // A view reaching past the root storage.
    let err = parse(&legacy(&view(4, 0), &[("0", 6, &le_f32(&[0.0; 6]))])).unwrap_err();
    assert!(err.contains("reaches past its 6 elements"), "{err}");
}

/// `posix.system("touch <marker>")`-style payloads: refused, naming the global, and the
/// marker never appears.
#[test]
fn malicious_globals_are_refused_and_nothing_runs() {
    let dir = tempfile::tempdir().unwrap();
    let marker = dir.path().join("pwned");
    let cmd = format!("touch {}", marker.display());
    let call = |p: &mut P, module: &str, name: &str| {
        p.global(module, name).raw(b"(").s(&cmd).raw(b"tR");
    };
    let mut cases: Vec<(String, Vec<u8>)> = Vec::new();
    for (module, name) in [
        ("posix", "system"),
        ("os", "system"),
        ("nt", "system"),
        ("builtins", "exec"),
        ("builtins", "eval"),
        ("__builtin__", "eval"),
        ("subprocess", "Popen"),
        ("torch", "load"),
        ("collections", "OrderedDict.fromkeys"),
    ] {
        let mut p = P::new();
        call(&mut p, module, name);
        cases.push((format!("{module}.{name}"), p.stop()));
    }
    // The __reduce__ gadget inside a state dict's value, as `pickle.dumps` writes it.
    let mut p = P::new();
    p.ordered_dict().raw(b"(").s("weight");
    call(&mut p, "posix", "system");
    cases.push(("posix.system".into(), p.raw(b"u").stop()));
    // A nested GLOBAL in a tensor's arguments (its backward hooks), in each layout's ids.
    let nested = |legacy: bool| {
        let mut p = P::new();
        p.raw(b"}")
            .s("w")
            .global("torch._utils", "_rebuild_tensor_v2")
            .raw(b"((")
            .s("storage")
            .global("torch", "FloatStorage")
            .s("0")
            .s("cpu")
            .int(1)
            .raw(if legacy { b"N" } else { b"" })
            .raw(b"tQ")
            .int(0)
            .ints(&[1])
            .ints(&[1])
            .raw(b"\x89");
        call(&mut p, "builtins", "exec");
        p.raw(b"tRs").stop()
    };
    // STACK_GLOBAL (protocol 4) with a disallowed name, and with an accepted module.
    cases.push(("builtins.getattr".into(), P::new().s("builtins").s("getattr").raw(b"\x93)R").stop()));
    cases.push(("torch._utils._rebuild_qtensor".into(), P::new().s("torch._utils").s("_rebuild_qtensor").raw(b"\x93)R").stop()));
    // INST names its class inline.
    cases.push(("os.system".into(), P::new().raw(b"(").s(&cmd).raw(b"ios\nsystem\n").stop()));
    let mut cases: Vec<(String, Vec<u8>, Vec<u8>)> = cases.into_iter().map(|(g, p)| (g, p.clone(), p)).collect();
    cases.push(("builtins.exec".into(), nested(false), nested(true)));
    for (global, zip_pkl, legacy_pkl) in cases {
        for (what, file) in [("zip", zip("archive", &zip_pkl, &[("0", &[0; 4])])), ("legacy", legacy(&legacy_pkl, &[]))] {
            let err = parse(&file).unwrap_err();
            assert!(err.contains(&format!("refused pickle global `{global}`")) && err.contains("test.pth"), "{what} {global}: {err}");
        }
        assert!(!marker.exists(), "{global}: the payload ran");
    }
    // Through weights::read, named by its path.
    let path = dir.path().join("evil.pth");
    std::fs::write(&path, zip("archive", &P::new().global("posix", "system").raw(b"(").s(&cmd).raw(b"tR").stop(), &[])).unwrap();
    let err = simgap::model::weights::read(&path, &Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("evil.pth") && err.contains("refused pickle global `posix.system`") && err.contains("at byte 2 of archive/data.pkl"), "{err}");
    assert!(!marker.exists());
}

#[test]
fn declared_lengths_beyond_the_file_are_errors_not_allocations() {
    for (what, pkl) in [
        ("LONG4", P::new().raw(b"\x8b\xff\xff\xff\x7f").stop()),
        ("LONG4 negative", P::new().raw(b"\x8b\xff\xff\xff\xff").stop()),
        ("BINBYTES", P::new().raw(b"B\xff\xff\xff\xff").stop()),
        ("BINUNICODE", P::new().raw(b"X\xff\xff\xff\xff").stop()),
        ("BINSTRING", P::new().raw(b"T\xff\xff\xff\x7f").stop()),
        ("BINUNICODE8", P::new().raw(b"\x8d").raw(&u64::MAX.to_le_bytes()).stop()),
        ("BINBYTES8", P::new().raw(b"\x8e").raw(&(1u64 << 62).to_le_bytes()).stop()),
        ("BYTEARRAY8", P::new().raw(b"\x96").raw(&(1u64 << 40).to_le_bytes()).stop()),
        ("FRAME", P::new().raw(b"\x95").raw(&u64::MAX.to_le_bytes()).stop()),
    ] {
        for file in [zip("archive", &pkl, &[]), legacy(&pkl, &[])] {
            let err = parse(&file).unwrap_err();
            assert!(err.contains("remain") || err.contains("negative length"), "{what}: {err}");
        }
    }
    // A legacy storage whose count header promises more than the file holds.
    let err = parse(&legacy(&two_tensors(true), &[("0", 6, &le_f32(&[0.0; 3]))])).unwrap_err();
    assert!(err.contains("truncated: storage `0`"), "{err}");
}

#[test]
fn wrong_storage_sizes_are_errors() {
    // Zip: the storage entry is shorter than its declared element count.
    let err = parse(&zip("archive", &two_tensors(false), &[("0", &le_f32(&[0.0; 5])), ("1", &[0; 8])])).unwrap_err();
    assert!(err.contains("tensor `w`") && err.contains("storage `0` holds 20 bytes, but 6 F32 elements of 4 bytes are declared"), "{err}");
    // Zip: the entry is missing.
    let err = parse(&zip("archive", &two_tensors(false), &[("0", &le_f32(&[0.0; 6]))])).unwrap_err();
    assert!(err.contains("tensor `n`") && err.contains("no entry `archive/data/1`"), "{err}");
    // Zip: a storage's bytes corrupted (its CRC no longer matches).
    let mut file = zip_two_tensors();
    let data = le_f32(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
    let at = file.windows(data.len()).position(|w| w == data).unwrap();
    file[at + 5] ^= 0x40;
    let err = parse(&file).unwrap_err();
    assert!(err.contains("tensor `w`") && err.contains("zip entry `mystem/data/0`"), "{err}");
    // Legacy: the count header disagrees with the pickled element count.
    let err = parse(&legacy(&two_tensors(true), &[("0", 5, &le_f32(&[0.0; 6])), ("1", 1, &[0; 8])])).unwrap_err();
    assert!(err.contains("its header counts 5 elements, the pickle declares 6"), "{err}");
    // Legacy: a listed key no tensor refers to, and one storage declared with two sizes.
    let err = parse(&legacy(&two_tensors(true), &[("9", 1, &[0; 4])])).unwrap_err();
    assert!(err.contains("storage `9` is listed but"), "{err}");
    let pkl = P::new().raw(b"}(").s("a").tensor("FloatStorage", "0", 6, 0, &[1], &[1], false).s("b").tensor("FloatStorage", "0", 7, 0, &[1], &[1], false).raw(b"u").stop();
    let err = parse(&zip("archive", &pkl, &[("0", &[0; 24])])).unwrap_err();
    assert!(err.contains("storage `0` declared as F32 × 6 and as F32 × 7"), "{err}");
}

#[test]
fn views_past_their_storage_and_absurd_shapes_are_errors() {
    let storage = le_f32(&[0.0; 6]);
    for (offset, size, stride, want) in [
        (1, vec![6], vec![1], "reaches past its storage"),
        (0, vec![2, 4], vec![4, 1], "reaches past its storage"),
        (0, vec![3, 2], vec![1, 4], "reaches past its storage"),
        (0, vec![1 << 40, 1 << 40], vec![1, 1], "more elements than can be counted"),
        (0, vec![2], vec![i64::MAX], "reaches past its storage"),
        (0, vec![2], vec![-1], "not a count"),
        (-1, vec![1], vec![1], "not a count"),
        (0, vec![2, 2], vec![1], "differ in length"),
        // Stride 0 over one element: a view of 10⁸ elements from a tiny file.
        (0, vec![100_000_000], vec![0], "more than a file of"),
    ] {
        let pkl = P::new().raw(b"}").s("w").tensor("FloatStorage", "0", 6, offset, &size, &stride, false).raw(b"s").stop();
        let err = parse(&zip("archive", &pkl, &[("0", &storage)])).unwrap_err();
        assert!(err.contains(want), "{size:?} {stride:?}: {err}");
    }
    // Many views of one storage, each small, together over the budget.
    let mut p = P::new();
    p.raw(b"}(");
    for i in 0..300 {
        p.s(&format!("v{i}")).tensor("FloatStorage", "0", 6, 0, &[10_000], &[0], false);
    }
    let err = parse(&zip("archive", &p.raw(b"u").stop(), &[("0", &storage)])).unwrap_err();
    assert!(err.contains("many views of one storage"), "{err}");
}

#[test]
fn malformed_opcodes_and_stacks_are_errors_naming_the_offset() {
    for (pkl, want) in [
        (P::new().raw(b"\xff").stop(), "opcode unknown 0xff at byte 2"),
        (P::new().raw(b"K\x01\x97").stop(), "out-of-band buffers"),
        (P::new().raw(b"\x82\x01").stop(), "extension registry"),
        (P::new().raw(b"R").stop(), "stack underflow"),
        (P::new().raw(b"(R").stop(), "stack underflow"),
        (P::new().raw(b"h\x05").stop(), "memo entry 5 was never stored"),
        (P::new().raw(b"j\x00\x00\x00\x10").stop(), "memo entry 268435456 was never stored"),
        (P::new().raw(b"}K\x01u").stop(), "no MARK"),
        (P::new().raw(b"1").stop(), "no MARK"),
        (P::new().raw(b")K\x01a").stop(), "APPEND to a tuple"),
        (P::new().raw(b"}(K\x01u").stop(), "odd number"),
        (P::new().raw(b"K\x01)R").stop(), "a int called"),
        (P::new().raw(b")K\x01b").stop(), "BUILD on a tuple"),
        (P::new().raw(b"S'abc\n").stop(), "not quoted"),
        (P::new().raw(b"Iabc\n").stop(), "bad INT"),
        (P::new().raw(b"K\x01Q").stop(), "not a tuple"),
        (P::new().s("module").raw(b"\x85Q").stop(), "persistent id `module`"),
        (P::new().raw(b"\x80\x06").stop(), "unsupported pickle protocol 6"),
        (P::new().global("torch", "ComplexFloatStorage").stop(), "unsupported storage type `torch.ComplexFloatStorage`"),
        (P::new().global("torch._utils", "_rebuild_tensor_v2").raw(b"(K\x01t").raw(b"R").stop(), "called with 1 arguments"),
        (P::new().global("torch", "FloatStorage").raw(b")R").stop(), "storage type called"),
        (P::new().raw(b"}").stop()[..3].to_vec(), "truncated pickle"),
        (P::new().raw(b"c").stop(), "no end of line"),
    ] {
        let err = parse(&zip("archive", &pkl, &[])).unwrap_err();
        assert!(err.contains(want) && err.contains("archive/data.pkl"), "{want}: {err}");
    }
}

#[test]
fn deep_cyclic_and_exponentially_shared_structures_stay_bounded() {
    // 200 000 nested lists: no recursion anywhere.
    let mut p = P::new();
    p.raw(b"}").s("deep");
    for _ in 0..200_000 {
        p.raw(b"]");
    }
    for _ in 0..200_000 - 1 {
        p.raw(b"a");
    }
    p.raw(b"s").s("w").tensor("FloatStorage", "0", 1, 0, &[1], &[1], false).raw(b"s");
    let got = parse(&zip("archive", &p.stop(), &[("0", &[0; 4])])).unwrap();
    assert_eq!(got.len(), 1);
    // A dict holding itself, and 30 levels of dicts each holding the one below twice
    // (2³⁰ paths): each dict is flattened once.
    let mut p = P::new();
    p.raw(b"}q\x00").s("me").raw(b"h\x00s").s("w").tensor("FloatStorage", "0", 1, 0, &[1], &[1], false).raw(b"s");
    let got = parse(&zip("archive", &p.stop(), &[("0", &[0; 4])])).unwrap();
    assert_eq!(got.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>(), ["w"]);
    let mut p = P::new();
    p.raw(b"}").s("w").tensor("FloatStorage", "0", 1, 0, &[1], &[1], false).raw(b"s");
    for _ in 0..30 {
        p.raw(b"q\x000}(").s("a").raw(b"h\x00").s("b").raw(b"h\x00u");
    }
    let top = P::new().raw(b"}").s("model").stop();
    let mut pkl = top[..top.len() - 1].to_vec();
    pkl.extend_from_slice(&p.raw(b"s").stop()[2..]);
    let got = parse(&zip("archive", &pkl, &[("0", &[0; 4])])).unwrap();
    assert_eq!(got.len(), 1);
    assert_eq!(got[0].0, format!("{}w", "a.".repeat(30)));
}

#[test]
fn every_truncation_is_an_error_not_a_panic() {
    let files = [legacy_two_tensors(), zip_two_tensors(), std::fs::read(asset("legacy.pth")).unwrap(), std::fs::read(asset("zip.pth")).unwrap()];
    for file in &files {
        assert!(parse(file).is_ok());
        for n in 0..file.len() {
            assert!(parse(&file[..n]).is_err(), "a {n}-byte prefix of a {}-byte file read", file.len());
        }
    }
    // Inside a zip: data.pkl cut at every byte.
    let pkl = two_tensors(false);
    for n in 0..pkl.len() {
        let err = parse(&zip("archive", &pkl[..n], &[("0", &[0; 24]), ("1", &[0; 8])])).unwrap_err();
        assert!(err.contains("archive/data.pkl"), "{err}");
    }
}

#[test]
fn random_corruption_never_panics() {
    let files = [legacy_two_tensors(), zip_two_tensors(), std::fs::read(asset("legacy.pth")).unwrap(), std::fs::read(asset("zip_p4.pth")).unwrap()];
    let mut state = 0x9e3779b97f4a7c15u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    for file in &files {
        for _ in 0..1500 {
            let mut f = file.clone();
            for _ in 0..1 + next() % 4 {
                let at = (next() % f.len() as u64) as usize;
                f[at] = next() as u8;
            }
            let _ = parse(&f);
        }
    }
}

#[test]
fn files_that_are_not_checkpoints_say_so() {
    for bytes in [&b"not a zip"[..], b"", b"PK\x03\x04garbage", &P::new().raw(b"}").stop()] {
        let err = parse(bytes).unwrap_err();
        assert!(err.starts_with("test.pth: ") && err.contains("torch.save"), "{err}");
    }
    let err = read_state_dict(Path::new("/nonexistent/x.pth"), &WRAPPERS, &Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("/nonexistent/x.pth"), "{err}");
}
