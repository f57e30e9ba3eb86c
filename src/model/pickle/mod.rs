//! A restricted reader of PyTorch checkpoints (`torch.save` files) in pure Rust: it
//! rebuilds the tensors of a state dict and never executes anything the file names.
//!
//! # The two layouts of `torch.save`
//!
//! - **Zip** (torch ≥ 1.6, the default): a zip archive (entries stored, not compressed)
//!   with `<prefix>/data.pkl`, the pickled object, and `<prefix>/data/<key>`, each a
//!   storage's raw little-endian bytes. `<prefix>` is any top folder (`archive`, the
//!   file's stem). A tensor's storage is a persistent id
//!   `('storage', <storage type>, key, location, numel)`.
//! - **Legacy** (torch < 1.6, or `_use_new_zipfile_serialization=False`): one file of
//!   consecutive pickles — the magic number `0x1950a86a20f9469cfc6c`, the protocol
//!   version 1001, a `sys_info` dict (`little_endian` …), the object, the list of storage
//!   keys — then, per key in that list's order, an 8-byte little-endian element count and
//!   that many elements' raw little-endian bytes. Persistent ids are
//!   `('storage', <storage type>, key, location, numel, view_metadata)`, with
//!   `view_metadata` None or `(view_key, offset, view_size)` (a storage view of very old
//!   files, supported).
//!
//! # The policy: nothing is executed
//!
//! Python's unpickler calls whatever globals a pickle names (`posix.system`,
//! `builtins.exec` …), which makes loading an untrusted `.pth` running its code. This
//! module interprets the pickle opcodes itself and resolves a global only when it is one
//! of [`ACCEPTED_GLOBALS`], the ones a state dict is rebuilt from; any other global is
//! refused at the `GLOBAL`/`STACK_GLOBAL`/`INST` opcode that names it, before anything could
//! call it. The accepted ones are not Python functions here either: each is a small Rust
//! rule that builds data (an ordered dict, a tuple, a description of a tensor view).
//!
//! # Bad input
//!
//! Every failure is a [`ModelError::Weights`] naming the file, and where it helps the byte
//! offset, opcode or tensor; nothing panics. Memory stays proportional to the file: every
//! declared length is checked against the bytes that remain before anything is allocated,
//! the pickle machine keeps objects in an arena (shared references stay shared, so no
//! input can make copies grow exponentially) and never recurses, and the tensors
//! materialised together hold at most 4 × the file's size + 1 Mi elements, so many views
//! of one storage cannot blow up memory.

mod machine;
mod value;

use super::ModelError;
use candle_core::{Device, Tensor};
use machine::*;
use value::*;
use std::collections::{HashMap, HashSet};
use std::io::Cursor;
use std::path::Path;

/// The pickle globals this reader accepts, as `module.name`: the functions and types
/// `torch.save` uses to rebuild tensors and ordered dicts. Everything else (`posix.system`,
/// `builtins.eval`, numpy's array rebuilders, `argparse.Namespace` …) is refused.
pub const ACCEPTED_GLOBALS: [&str; 16] = [
    "collections.OrderedDict",
    "torch._utils._rebuild_tensor_v2",
    "torch._utils._rebuild_tensor",
    "torch._utils._rebuild_parameter",
    "torch._utils._rebuild_parameter_with_state",
    "torch.Size",
    "torch.FloatStorage",
    "torch.DoubleStorage",
    "torch.HalfStorage",
    "torch.BFloat16Storage",
    "torch.LongStorage",
    "torch.IntStorage",
    "torch.ShortStorage",
    "torch.CharStorage",
    "torch.ByteStorage",
    "torch.BoolStorage",
];

/// Reads the tensors of the state dict in the PyTorch checkpoint at `path` (either layout
/// of `torch.save`): those of the pickled dict itself when it holds tensors, else those of
/// the first of `wrappers` (`state_dict`, `model` …) whose value is a dict holding tensors.
/// Nested dicts are flattened with `.`-joined names; values that are not tensors
/// (`epoch: 3`) are skipped. The names keep the dict's order. Empty when no such dict
/// exists; an error for a file that is not a checkpoint, is corrupt, or names a global
/// outside [`ACCEPTED_GLOBALS`].
pub fn read_state_dict(path: &Path, wrappers: &[&str], device: &Device) -> Result<Vec<(String, Tensor)>, ModelError> {
    let source = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| ModelError::Weights(format!("{source}: {e}")))?;
    parse_state_dict(&bytes, &source, wrappers, device)
}

/// [`read_state_dict`] for a checkpoint already in memory; `source` names it in errors.
pub fn parse_state_dict(bytes: &[u8], source: &str, wrappers: &[&str], device: &Device) -> Result<Vec<(String, Tensor)>, ModelError> {
    let fail = |m: String| ModelError::Weights(format!("{source}: {m}"));
    let checkpoint = Checkpoint::parse(bytes).map_err(fail)?;
    let entries = checkpoint.state_dict(wrappers);
    let limit = bytes.len().saturating_mul(4).saturating_add(1 << 20);
    let mut used = 0usize;
    let mut out = Vec::with_capacity(entries.len());
    for (name, spec) in entries {
        let t = checkpoint.materialise(spec, &mut used, limit, bytes.len(), device).map_err(|e| fail(format!("tensor `{name}`: {e}")))?;
        out.push((name, t));
    }
    Ok(out)
}

/// The legacy layout's first pickle.
const LEGACY_MAGIC: i128 = 0x1950a86a20f9469cfc6c;
/// The legacy layout's protocol version.
const LEGACY_PROTOCOL: i128 = 1001;
/// The deepest nesting of dicts flattened into names.
const MAX_NESTING: usize = 32;

/// Where the storages' bytes are.
enum Storages<'a> {
    /// Zip layout: `<prefix>data/<key>` entries (`found`: those already located and their
    /// CRC checked, so that many tensors of one storage read it once).
    Zip { archive: std::cell::RefCell<zip::ZipArchive<Cursor<&'a [u8]>>>, bytes: &'a [u8], prefix: String, found: std::cell::RefCell<HashMap<String, &'a [u8]>> },
    /// Legacy layout: each key's bytes, cut from the file.
    Legacy(HashMap<String, &'a [u8]>),
}

/// A parsed checkpoint: the pickled object and where its storages' bytes are.
struct Checkpoint<'a> {
    objs: Vec<Obj>,
    root: Id,
    storages: Storages<'a>,
}

/// An uncompressed zip entry's bytes (None: no such entry), its CRC checked, cut from
/// `bytes` without copying.
fn zip_entry<'a>(archive: &mut zip::ZipArchive<Cursor<&'a [u8]>>, bytes: &'a [u8], name: &str) -> Result<Option<&'a [u8]>, String> {
    let mut f = match archive.by_name(name) {
        Ok(f) => f,
        Err(zip::result::ZipError::FileNotFound) => return Ok(None),
        Err(e) => return Err(format!("zip entry `{name}`: {e}")),
    };
    if f.encrypted() {
        return Err(format!("zip entry `{name}` is encrypted"));
    }
    if f.compression() != zip::CompressionMethod::Stored {
        return Err(format!("zip entry `{name}` is compressed ({}); torch.save stores entries uncompressed", f.compression()));
    }
    let size = f.size();
    let start = f.data_start().ok_or_else(|| format!("zip entry `{name}`: no data offset"))?;
    let range = start.checked_add(size).filter(|&end| end <= bytes.len() as u64).map(|end| start as usize..end as usize);
    let range = range.ok_or_else(|| format!("zip entry `{name}` claims {size} bytes at byte {start}, past the end of the file ({} bytes)", bytes.len()))?;
    // Reading it through checks its CRC (into a sink: nothing is allocated).
    let read = std::io::copy(&mut f, &mut std::io::sink()).map_err(|e| format!("zip entry `{name}`: {e}"))?;
    if read != size {
        return Err(format!("zip entry `{name}` holds {read} bytes, {size} declared"));
    }
    Ok(Some(&bytes[range]))
}

impl<'a> Checkpoint<'a> {
    fn parse(bytes: &'a [u8]) -> Result<Self, String> {
        if bytes.starts_with(b"PK\x03\x04") {
            Self::parse_zip(bytes)
        } else {
            Self::parse_legacy(bytes)
        }
    }

    fn parse_zip(bytes: &'a [u8]) -> Result<Self, String> {
        let mut archive = zip::ZipArchive::new(Cursor::new(bytes)).map_err(|e| format!("a zip archive, but not one torch.save wrote: {e}"))?;
        let names: Vec<String> = archive.file_names().filter_map(Result::ok).map(|n| n.into_owned()).collect();
        let pkl = names.iter().find(|n| n.ends_with("/data.pkl") && n.matches('/').count() == 1).or_else(|| names.iter().find(|n| *n == "data.pkl"));
        let pkl = pkl.ok_or("a zip archive without `<folder>/data.pkl`: not a checkpoint written by torch.save")?.clone();
        let prefix = pkl[..pkl.len() - "data.pkl".len()].to_string();
        if let Some(order) = zip_entry(&mut archive, bytes, &format!("{prefix}byteorder"))? {
            if order.trim_ascii() != b"little" {
                return Err(format!("byte order `{}`: only little-endian checkpoints are supported", String::from_utf8_lossy(order).trim()));
            }
        }
        let data = zip_entry(&mut archive, bytes, &pkl)?.ok_or_else(|| format!("zip entry `{pkl}` vanished"))?;
        let mut m = Machine::new(data, 0, &pkl, Layout::Zip);
        let root = m.run()?;
        Ok(Checkpoint { objs: m.objs, root, storages: Storages::Zip { archive: std::cell::RefCell::new(archive), bytes, prefix, found: Default::default() } })
    }

    fn parse_legacy(bytes: &'a [u8]) -> Result<Self, String> {
        let not_legacy = |e: String| format!("not a PyTorch checkpoint written by torch.save (neither a zip archive nor the legacy format: {e})");
        let mut pos = 0;
        let small = |pos: &mut usize, what: &str| -> Result<Machine<'a>, String> {
            let mut m = Machine::new(&bytes[*pos..], *pos, "", Layout::Legacy);
            let id = m.run().map_err(|e| format!("its {what}: {e}"))?;
            *pos += m.pos;
            m.stack.clear();
            m.stack.push(id);
            Ok(m)
        };
        let magic = small(&mut pos, "magic number").map_err(not_legacy)?;
        if magic.objs[magic.stack[0]] != Obj::Int(LEGACY_MAGIC) {
            return Err(not_legacy(format!("its first pickle is a {}, not the magic number", magic.objs[magic.stack[0]].kind())));
        }
        let version = small(&mut pos, "protocol version")?;
        if version.objs[version.stack[0]] != Obj::Int(LEGACY_PROTOCOL) {
            return Err(format!("legacy torch.save format: protocol version {:?}, expected {LEGACY_PROTOCOL}", version.objs[version.stack[0]]));
        }
        let info = small(&mut pos, "sys_info")?;
        if let Obj::Dict(pairs) = &info.objs[info.stack[0]] {
            for &(k, v) in pairs {
                if info.objs[k] == Obj::Str("little_endian".into()) && info.objs[v] != Obj::Bool(true) {
                    return Err("legacy torch.save format: written big-endian, only little-endian checkpoints are supported".into());
                }
            }
        }
        let object_at = pos;
        let mut object = Machine::new(&bytes[pos..], pos, "", Layout::Legacy);
        let root = object.run()?;
        pos += object.pos;
        let keys = small(&mut pos, "storage key list")?;
        let key_ids = keys.items(keys.stack[0], "the storage key list")?;
        let mut storages = HashMap::new();
        for &k in key_ids {
            let key = match &keys.objs[k] {
                Obj::Str(s) => s.clone(),
                Obj::Int(v) => v.to_string(),
                o => return Err(format!("legacy torch.save format: a storage key is a {}", o.kind())),
            };
            let &(elem, numel) = object.declared.get(&key).ok_or_else(|| format!("legacy torch.save format: storage `{key}` is listed but the object (at byte {object_at}) never refers to it"))?;
            let header = bytes.get(pos..pos + 8).ok_or_else(|| format!("truncated: storage `{key}`'s element count at byte {pos} is missing"))?;
            let count = i64::from_le_bytes(header.try_into().unwrap_or_default());
            pos += 8;
            if u64::try_from(count) != Ok(numel) {
                return Err(format!("storage `{key}` at byte {}: its header counts {count} elements, the pickle declares {numel}", pos - 8));
            }
            let len = numel.checked_mul(elem.size() as u64).filter(|&n| n <= (bytes.len() - pos) as u64);
            let len = len.ok_or_else(|| format!("truncated: storage `{key}` at byte {pos} needs {numel} × {} bytes, {} remain", elem.size(), bytes.len() - pos))? as usize;
            if storages.insert(key.clone(), &bytes[pos..pos + len]).is_some() {
                return Err(format!("storage `{key}` is listed twice"));
            }
            pos += len;
        }
        Ok(Checkpoint { objs: object.objs, root, storages: Storages::Legacy(storages) })
    }

    /// A dict's entries with the later of duplicate keys kept; keys that are not str or int skipped.
    fn entries(&self, id: Id) -> Vec<(String, Id)> {
        let Obj::Dict(pairs) = &self.objs[id] else { return Vec::new() };
        let mut out: Vec<(String, Id)> = Vec::new();
        let mut at: HashMap<String, usize> = HashMap::new();
        for &(k, v) in pairs {
            let name = match &self.objs[k] {
                Obj::Str(s) => s.clone(),
                Obj::Int(i) => i.to_string(),
                _ => continue,
            };
            match at.get(&name) {
                Some(&i) => out[i].1 = v,
                None => {
                    at.insert(name.clone(), out.len());
                    out.push((name, v));
                }
            }
        }
        out
    }

    /// The tensors under dict `id`, nested dicts flattened (each dict visited once, at most
    /// [`MAX_NESTING`] deep).
    fn flatten<'s>(&'s self, id: Id, prefix: &str, depth: usize, seen: &mut HashSet<Id>, out: &mut Vec<(String, &'s TensorSpec)>) {
        for (name, v) in self.entries(id) {
            let name = if prefix.is_empty() { name } else { format!("{prefix}.{name}") };
            match &self.objs[v] {
                Obj::Tensor(t) => out.push((name, t)),
                Obj::Dict(_) if depth < MAX_NESTING && seen.insert(v) => self.flatten(v, &name, depth + 1, seen, out),
                _ => {}
            }
        }
    }

    /// The state dict: the top level's tensors when it holds any directly, else the first
    /// wrapper's.
    fn state_dict(&self, wrappers: &[&str]) -> Vec<(String, &TensorSpec)> {
        let top = self.entries(self.root);
        let collect = |id: Id| {
            let mut out = Vec::new();
            self.flatten(id, "", 0, &mut HashSet::from([id]), &mut out);
            out
        };
        if top.iter().any(|(_, v)| matches!(self.objs[*v], Obj::Tensor(_))) {
            return collect(self.root);
        }
        for w in wrappers {
            if let Some(&(_, v)) = top.iter().find(|(n, _)| n == w) {
                let found = collect(v);
                if !found.is_empty() {
                    return found;
                }
            }
        }
        Vec::new()
    }

    /// A storage's bytes, checked against its declared size.
    fn storage_bytes(&self, s: &StorageRef) -> Result<&'a [u8], String> {
        let bytes = match &self.storages {
            Storages::Zip { archive, bytes, prefix, found } => {
                let cached = found.borrow().get(&s.key).copied();
                match cached {
                    Some(b) => b,
                    None => {
                        let name = format!("{prefix}data/{}", s.key);
                        let b = zip_entry(&mut archive.borrow_mut(), bytes, &name)?.ok_or_else(|| format!("its storage `{}` has no entry `{name}` in the archive", s.key))?;
                        found.borrow_mut().insert(s.key.clone(), b);
                        b
                    }
                }
            }
            Storages::Legacy(map) => map.get(&s.key).copied().ok_or_else(|| format!("its storage `{}` is not in the file's storage list", s.key))?,
        };
        let want = s.numel.checked_mul(s.elem.size() as u64);
        if want != Some(bytes.len() as u64) {
            return Err(format!("storage `{}` holds {} bytes, but {} {:?} elements of {} bytes are declared", s.key, bytes.len(), s.numel, s.elem, s.elem.size()));
        }
        Ok(bytes)
    }

    /// Copies a tensor's strided view out of its storage into a contiguous candle tensor,
    /// counting its elements into `used` (at most `limit`).
    fn materialise(&self, t: &TensorSpec, used: &mut usize, limit: usize, file_len: usize, device: &Device) -> Result<Tensor, String> {
        let describe = || format!("storage offset {}, size {:?}, stride {:?}", t.offset, t.size, t.stride);
        let src = self.storage_bytes(&t.storage)?;
        let (base, avail) = t.storage.view.unwrap_or((0, t.storage.numel));
        let numel = t.size.iter().try_fold(1u64, |a, &d| a.checked_mul(d)).ok_or_else(|| format!("its shape {:?} has more elements than can be counted", t.size))?;
        if numel > 0 {
            let last = t.size.iter().zip(&t.stride).try_fold(t.offset, |a, (&d, &s)| (d - 1).checked_mul(s).and_then(|x| a.checked_add(x)));
            if last.is_none_or(|l| l >= avail) {
                return Err(format!("its view ({}) reaches past its storage `{}` of {avail} elements", describe(), t.storage.key));
            }
        }
        let total = usize::try_from(numel).ok().and_then(|n| used.checked_add(n)).filter(|&n| n <= limit);
        *used = total.ok_or_else(|| format!("it and the tensors before it have more than {limit} elements, more than a file of {file_len} bytes can hold (many views of one storage?)"))?;
        // All indices below are < base + avail ≤ numel of the storage, so in bounds of `src`.
        let (numel, base) = (numel as usize, (base + t.offset) as usize);
        let es = t.storage.elem.size();
        let size: Vec<usize> = t.size.iter().map(|&d| d as usize).collect();
        let stride: Vec<usize> = t.size.iter().zip(&t.stride).map(|(&d, &s)| if d == 1 { 0 } else { s as usize }).collect();
        let raw = gather(src, es, base, &size, &stride, numel);
        let data = convert(raw, t.storage.elem);
        Tensor::from_raw_buffer(&data, t.storage.elem.dtype(), &size, device).map_err(|e| e.to_string())
    }
}

/// The elements of a strided view in row-major order, `es` bytes each. The caller has
/// checked that every index (`base` + Σ index × stride) lies inside `src`.
fn gather(src: &[u8], es: usize, base: usize, size: &[usize], stride: &[usize], numel: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(numel * es);
    if numel == 0 {
        return out;
    }
    let mut want = 1;
    let mut contiguous = true;
    for d in (0..size.len()).rev() {
        if size[d] != 1 && stride[d] != want {
            contiguous = false;
        }
        want *= size[d];
    }
    if contiguous {
        out.extend_from_slice(&src[base * es..(base + numel) * es]);
        return out;
    }
    let nd = size.len();
    let (inner, inner_stride) = (size[nd - 1], stride[nd - 1]);
    let mut index = vec![0usize; nd];
    let mut start = base;
    loop {
        for i in 0..inner {
            let at = (start + i * inner_stride) * es;
            out.extend_from_slice(&src[at..at + es]);
        }
        let mut d = nd - 1;
        loop {
            if d == 0 {
                return out;
            }
            d -= 1;
            index[d] += 1;
            start += stride[d];
            if index[d] < size[d] {
                break;
            }
            start -= stride[d] * size[d];
            index[d] = 0;
        }
    }
}

/// Raw little-endian elements into the candle dtype's native bytes: narrower signed
/// integers widened to i64, bools made 0/1.
fn convert(mut raw: Vec<u8>, elem: Elem) -> Vec<u8> {
    match elem {
        Elem::I32 => raw.chunks_exact(4).flat_map(|c| i64::from(i32::from_le_bytes([c[0], c[1], c[2], c[3]])).to_ne_bytes()).collect(),
        Elem::I16 => raw.chunks_exact(2).flat_map(|c| i64::from(i16::from_le_bytes([c[0], c[1]])).to_ne_bytes()).collect(),
        Elem::I8 => raw.iter().flat_map(|&b| i64::from(b as i8).to_ne_bytes()).collect(),
        Elem::Bool => {
            raw.iter_mut().for_each(|b| *b = u8::from(*b != 0));
            raw
        }
        _ => {
            if cfg!(target_endian = "big") {
                raw.chunks_exact_mut(elem.size()).for_each(<[u8]>::reverse);
            }
            raw
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn longs_decode_in_twos_complement() {
        assert_eq!(decode_long(&[]), Some(0));
        assert_eq!(decode_long(&[0xff]), Some(-1));
        assert_eq!(decode_long(&[0x00, 0x80]), Some(-32768));
        assert_eq!(decode_long(&[0x80, 0x00]), Some(128));
        assert_eq!(decode_long(&0x1950a86a20f9469cfc6ci128.to_le_bytes()[..10]), Some(LEGACY_MAGIC));
        assert_eq!(decode_long(&[1; 17]), None);
    }

    #[test]
    fn gather_follows_strides_offsets_and_zero_strides() {
        let src: Vec<u8> = (0..12).collect();
        // A (2, 3) storage read transposed: (3, 2) with stride (1, 3).
        assert_eq!(gather(&src, 1, 0, &[3, 2], &[1, 3], 6), [0, 3, 1, 4, 2, 5]);
        assert_eq!(gather(&src, 1, 2, &[3], &[2], 3), [2, 4, 6]);
        assert_eq!(gather(&src, 1, 5, &[2, 3], &[0, 0], 6), [5; 6]);
        assert_eq!(gather(&src, 2, 1, &[2, 2], &[2, 1], 4), [2, 3, 4, 5, 6, 7, 8, 9]);
        assert_eq!(gather(&src, 4, 2, &[], &[], 1), [8, 9, 10, 11]);
        assert!(gather(&src, 4, 2, &[0, 3], &[3, 1], 0).is_empty());
    }

    #[test]
    fn text_arguments_unescape() {
        assert_eq!(unescape_string(b"'a\\nb\\x41\\101\\\\'").unwrap(), b"a\nbAA\\");
        assert!(unescape_string(b"abc").is_err());
        assert_eq!(raw_unicode_escape(b"w\\u00e9ight\\U0001F600\\x"), "w\u{e9}ight\u{1F600}\\x");
    }

    #[test]
    fn only_the_listed_globals_resolve() {
        for g in ACCEPTED_GLOBALS {
            let (m, n) = g.rsplit_once('.').unwrap();
            assert!(resolve_global(m, n).is_ok(), "{g}");
        }
        for (m, n) in [("posix", "system"), ("builtins", "eval"), ("torch", "load"), ("torch._utils", "_rebuild_qtensor"), ("collections", "OrderedDict.fromkeys"), ("torch.storage", "UntypedStorage")]
        {
            assert!(resolve_global(m, n).is_err(), "{m}.{n}");
        }
        assert!(resolve_global("posix", "system").unwrap_err().contains("refused pickle global `posix.system`"));
        assert!(resolve_global("torch", "ComplexFloatStorage").unwrap_err().contains("unsupported storage type"));
    }
}
