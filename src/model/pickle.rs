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

use super::ModelError;
use candle_core::{DType, Device, Tensor};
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

/// An index into the machine's object arena.
type Id = usize;
const NONE: Id = 0;
const TRUE: Id = 1;
const FALSE: Id = 2;

/// A storage's element type, from its storage class (`torch.FloatStorage` …).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Elem {
    F32,
    F64,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl Elem {
    fn from_storage(name: &str) -> Option<Elem> {
        Some(match name {
            "FloatStorage" => Elem::F32,
            "DoubleStorage" => Elem::F64,
            "HalfStorage" => Elem::F16,
            "BFloat16Storage" => Elem::BF16,
            "LongStorage" => Elem::I64,
            "IntStorage" => Elem::I32,
            "ShortStorage" => Elem::I16,
            "CharStorage" => Elem::I8,
            "ByteStorage" => Elem::U8,
            "BoolStorage" => Elem::Bool,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Elem::F64 | Elem::I64 => 8,
            Elem::F32 | Elem::I32 => 4,
            Elem::F16 | Elem::BF16 | Elem::I16 => 2,
            Elem::I8 | Elem::U8 | Elem::Bool => 1,
        }
    }

    /// The candle dtype it becomes (the signed integers narrower than 64 bits widen to I64,
    /// bools become U8 0/1).
    fn dtype(self) -> DType {
        match self {
            Elem::F32 => DType::F32,
            Elem::F64 => DType::F64,
            Elem::F16 => DType::F16,
            Elem::BF16 => DType::BF16,
            Elem::I64 | Elem::I32 | Elem::I16 | Elem::I8 => DType::I64,
            Elem::U8 | Elem::Bool => DType::U8,
        }
    }
}

/// The accepted globals that can be called.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Callable {
    OrderedDict,
    RebuildTensorV2,
    RebuildTensor,
    RebuildParameter,
    RebuildParameterWithState,
    Size,
}

/// A storage a persistent id refers to.
#[derive(Debug, Clone, PartialEq)]
struct StorageRef {
    key: String,
    elem: Elem,
    /// The root storage's element count.
    numel: u64,
    /// A legacy storage view: (element offset, element count) into the root storage.
    view: Option<(u64, u64)>,
}

/// A tensor as `_rebuild_tensor_v2` describes it: a strided view of a storage.
#[derive(Debug, Clone, PartialEq)]
struct TensorSpec {
    storage: StorageRef,
    offset: u64,
    size: Vec<u64>,
    stride: Vec<u64>,
}

/// An object of the pickle machine. Containers hold arena ids, so shared objects stay shared.
#[derive(Debug, Clone, PartialEq)]
enum Obj {
    None,
    Bool(bool),
    Int(i128),
    /// An integer beyond 128 bits (its value is never needed).
    BigInt,
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Id>),
    List(Vec<Id>),
    Dict(Vec<(Id, Id)>),
    Set(Vec<Id>),
    Callable(Callable),
    StorageType(Elem),
    Storage(Box<StorageRef>),
    Tensor(Box<TensorSpec>),
}

impl Obj {
    fn kind(&self) -> &'static str {
        match self {
            Obj::None => "None",
            Obj::Bool(_) => "bool",
            Obj::Int(_) | Obj::BigInt => "int",
            Obj::Float(_) => "float",
            Obj::Str(_) => "str",
            Obj::Bytes(_) => "bytes",
            Obj::Tuple(_) => "tuple",
            Obj::List(_) => "list",
            Obj::Dict(_) => "dict",
            Obj::Set(_) => "set",
            Obj::Callable(_) => "accepted callable",
            Obj::StorageType(_) => "storage type",
            Obj::Storage(_) => "storage",
            Obj::Tensor(_) => "tensor",
        }
    }
}

/// Which layout's persistent ids to expect.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    Zip,
    Legacy,
}

/// Resolves a global, refusing every one outside [`ACCEPTED_GLOBALS`].
fn resolve_global(module: &str, name: &str) -> Result<Obj, String> {
    if let ("torch", Some(e)) = (module, Elem::from_storage(name)) {
        return Ok(Obj::StorageType(e));
    }
    Ok(match (module, name) {
        ("collections", "OrderedDict") => Obj::Callable(Callable::OrderedDict),
        ("torch._utils", "_rebuild_tensor_v2") => Obj::Callable(Callable::RebuildTensorV2),
        ("torch._utils", "_rebuild_tensor") => Obj::Callable(Callable::RebuildTensor),
        ("torch._utils", "_rebuild_parameter") => Obj::Callable(Callable::RebuildParameter),
        ("torch._utils", "_rebuild_parameter_with_state") => Obj::Callable(Callable::RebuildParameterWithState),
        ("torch", "Size") => Obj::Callable(Callable::Size),
        ("torch" | "torch.storage", n) if n.ends_with("Storage") => {
            return Err(format!("unsupported storage type `{module}.{name}` (supported: {})", ACCEPTED_GLOBALS.iter().filter(|g| g.ends_with("Storage")).copied().collect::<Vec<_>>().join(", ")))
        }
        _ => {
            return Err(format!(
                "refused pickle global `{module}.{name}`: only the globals that rebuild tensors and ordered dicts are accepted ({}); nothing in the file is executed",
                ACCEPTED_GLOBALS.join(", ")
            ))
        }
    })
}

/// An opcode's name for messages.
fn opcode_name(op: u8) -> &'static str {
    match op {
        b'(' => "MARK",
        b'.' => "STOP",
        b'0' => "POP",
        b'1' => "POP_MARK",
        b'2' => "DUP",
        b'F' => "FLOAT",
        b'I' => "INT",
        b'J' => "BININT",
        b'K' => "BININT1",
        b'L' => "LONG",
        b'M' => "BININT2",
        b'N' => "NONE",
        b'P' => "PERSID",
        b'Q' => "BINPERSID",
        b'R' => "REDUCE",
        b'S' => "STRING",
        b'T' => "BINSTRING",
        b'U' => "SHORT_BINSTRING",
        b'V' => "UNICODE",
        b'X' => "BINUNICODE",
        b'a' => "APPEND",
        b'b' => "BUILD",
        b'c' => "GLOBAL",
        b'd' => "DICT",
        b'}' => "EMPTY_DICT",
        b'e' => "APPENDS",
        b'g' => "GET",
        b'h' => "BINGET",
        b'i' => "INST",
        b'j' => "LONG_BINGET",
        b'l' => "LIST",
        b']' => "EMPTY_LIST",
        b'o' => "OBJ",
        b'p' => "PUT",
        b'q' => "BINPUT",
        b'r' => "LONG_BINPUT",
        b's' => "SETITEM",
        b't' => "TUPLE",
        b')' => "EMPTY_TUPLE",
        b'u' => "SETITEMS",
        b'G' => "BINFLOAT",
        0x80 => "PROTO",
        0x81 => "NEWOBJ",
        0x82 => "EXT1",
        0x83 => "EXT2",
        0x84 => "EXT4",
        0x85 => "TUPLE1",
        0x86 => "TUPLE2",
        0x87 => "TUPLE3",
        0x88 => "NEWTRUE",
        0x89 => "NEWFALSE",
        0x8a => "LONG1",
        0x8b => "LONG4",
        b'B' => "BINBYTES",
        b'C' => "SHORT_BINBYTES",
        0x8c => "SHORT_BINUNICODE",
        0x8d => "BINUNICODE8",
        0x8e => "BINBYTES8",
        0x8f => "EMPTY_SET",
        0x90 => "ADDITEMS",
        0x91 => "FROZENSET",
        0x92 => "NEWOBJ_EX",
        0x93 => "STACK_GLOBAL",
        0x94 => "MEMOIZE",
        0x95 => "FRAME",
        0x96 => "BYTEARRAY8",
        0x97 => "NEXT_BUFFER",
        0x98 => "READONLY_BUFFER",
        _ => "unknown",
    }
}

/// A little-endian two's-complement integer (LONG1/LONG4); None beyond 128 bits.
fn decode_long(bytes: &[u8]) -> Option<i128> {
    if bytes.len() > 16 {
        return None;
    }
    let fill = if bytes.last().is_some_and(|b| b & 0x80 != 0) { 0xff } else { 0 };
    let mut buf = [fill; 16];
    buf[..bytes.len()].copy_from_slice(bytes);
    Some(i128::from_le_bytes(buf))
}

/// Unescapes a protocol-0 `STRING` argument: a Python repr of a byte string.
fn unescape_string(line: &[u8]) -> Result<Vec<u8>, String> {
    let quoted = line.len() >= 2 && (line[0] == b'\'' || line[0] == b'"') && line[line.len() - 1] == line[0];
    if !quoted {
        return Err("STRING argument is not quoted".into());
    }
    let body = &line[1..line.len() - 1];
    let mut out = Vec::with_capacity(body.len());
    let mut i = 0;
    while i < body.len() {
        let c = body[i];
        i += 1;
        if c != b'\\' || i >= body.len() {
            out.push(c);
            continue;
        }
        let e = body[i];
        i += 1;
        match e {
            b'n' => out.push(b'\n'),
            b't' => out.push(b'\t'),
            b'r' => out.push(b'\r'),
            b'\\' | b'\'' | b'"' => out.push(e),
            b'x' => {
                let hex = body.get(i..i + 2).and_then(|h| std::str::from_utf8(h).ok()).and_then(|h| u8::from_str_radix(h, 16).ok()).ok_or("bad \\x escape in STRING")?;
                out.push(hex);
                i += 2;
            }
            b'0'..=b'7' => {
                let mut v = u32::from(e - b'0');
                for _ in 0..2 {
                    match body.get(i) {
                        Some(d @ b'0'..=b'7') => {
                            v = v * 8 + u32::from(d - b'0');
                            i += 1;
                        }
                        _ => break,
                    }
                }
                out.push(v as u8);
            }
            _ => {
                out.push(b'\\');
                out.push(e);
            }
        }
    }
    Ok(out)
}

/// Decodes a protocol-0 `UNICODE` argument (Python's raw-unicode-escape: Latin-1 with
/// `\uXXXX` and `\UXXXXXXXX` escapes).
fn raw_unicode_escape(line: &[u8]) -> String {
    let mut out = String::with_capacity(line.len());
    let mut i = 0;
    while i < line.len() {
        if line[i] == b'\\' && i + 1 < line.len() && (line[i + 1] == b'u' || line[i + 1] == b'U') {
            let n = if line[i + 1] == b'u' { 4 } else { 8 };
            let c = line.get(i + 2..i + 2 + n).and_then(|h| std::str::from_utf8(h).ok()).and_then(|h| u32::from_str_radix(h, 16).ok()).and_then(char::from_u32);
            if let Some(c) = c {
                out.push(c);
                i += 2 + n;
                continue;
            }
        }
        out.push(char::from(line[i]));
        i += 1;
    }
    out
}

/// The pickle machine: runs one pickle's opcodes, building data only.
struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    /// Where `data` starts in the file (for messages).
    base: usize,
    /// What `data` is, for messages (`archive/data.pkl`; empty for the file itself).
    part: String,
    layout: Layout,
    objs: Vec<Obj>,
    stack: Vec<Id>,
    marks: Vec<usize>,
    memo: HashMap<u64, Id>,
    /// Every storage a persistent id declared: key → (element type, element count).
    declared: HashMap<String, (Elem, u64)>,
}

impl<'a> Machine<'a> {
    fn new(data: &'a [u8], base: usize, part: &str, layout: Layout) -> Self {
        Machine {
            data,
            pos: 0,
            base,
            part: part.to_string(),
            layout,
            objs: vec![Obj::None, Obj::Bool(true), Obj::Bool(false)],
            stack: Vec::new(),
            marks: Vec::new(),
            memo: HashMap::new(),
            declared: HashMap::new(),
        }
    }

    /// Runs to STOP; returns the pickled object. Errors name the opcode and its offset.
    fn run(&mut self) -> Result<Id, String> {
        loop {
            let at = self.pos;
            let Some(&op) = self.data.get(at) else {
                let part = if self.part.is_empty() { String::new() } else { format!(" of {}", self.part) };
                return Err(format!("truncated pickle: it ends at byte {}{part} before its STOP opcode", self.base + at));
            };
            self.pos += 1;
            match self.step(op) {
                Ok(Some(result)) => return Ok(result),
                Ok(None) => {}
                Err(e) => {
                    let part = if self.part.is_empty() { String::new() } else { format!(" of {}", self.part) };
                    return Err(format!("{e} (opcode {} 0x{op:02x} at byte {}{part})", opcode_name(op), self.base + at));
                }
            }
        }
    }

    fn take(&mut self, n: u64) -> Result<&'a [u8], String> {
        let remain = self.data.len() - self.pos;
        if n > remain as u64 {
            return Err(format!("it declares {n} bytes but only {remain} remain (truncated or corrupt)"));
        }
        let s = &self.data[self.pos..self.pos + n as usize];
        self.pos += n as usize;
        Ok(s)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let s = self.take(N as u64)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.array::<1>()?[0])
    }

    fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    fn len_i32(&mut self) -> Result<u64, String> {
        let n = i32::from_le_bytes(self.array()?);
        u64::try_from(n).map_err(|_| format!("negative length {n}"))
    }

    fn u64(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    /// A protocol-0 argument: the bytes up to the next newline.
    fn line(&mut self) -> Result<&'a [u8], String> {
        let rest = &self.data[self.pos..];
        let n = rest.iter().position(|&b| b == b'\n').ok_or("truncated: its argument has no end of line")?;
        self.pos += n + 1;
        Ok(&rest[..n])
    }

    fn text_line(&mut self) -> Result<String, String> {
        Ok(String::from_utf8_lossy(self.line()?).into_owned())
    }

    fn alloc(&mut self, o: Obj) -> Id {
        self.objs.push(o);
        self.objs.len() - 1
    }

    fn push(&mut self, o: Obj) {
        let id = self.alloc(o);
        self.stack.push(id);
    }

    fn floor(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }

    fn pop(&mut self) -> Result<Id, String> {
        if self.stack.len() <= self.floor() {
            return Err("stack underflow".into());
        }
        Ok(self.stack.pop().unwrap_or(NONE))
    }

    fn top(&self) -> Result<Id, String> {
        if self.stack.len() <= self.floor() {
            return Err("stack underflow".into());
        }
        Ok(self.stack[self.stack.len() - 1])
    }

    fn pop_mark(&mut self) -> Result<Vec<Id>, String> {
        let m = self.marks.pop().ok_or("no MARK to pop to")?;
        Ok(self.stack.split_off(m))
    }

    fn memo_get(&mut self, key: u64) -> Result<(), String> {
        let id = *self.memo.get(&key).ok_or_else(|| format!("memo entry {key} was never stored"))?;
        self.stack.push(id);
        Ok(())
    }

    fn memo_put(&mut self, key: u64) -> Result<(), String> {
        let id = self.top()?;
        self.memo.insert(key, id);
        Ok(())
    }

    fn int(&self, id: Id, what: &str) -> Result<i128, String> {
        match &self.objs[id] {
            Obj::Int(v) => Ok(*v),
            Obj::Bool(b) => Ok(i128::from(*b)),
            Obj::BigInt => Err(format!("{what} is an integer too large")),
            o => Err(format!("{what} is a {}, not an int", o.kind())),
        }
    }

    fn uint(&self, id: Id, what: &str) -> Result<u64, String> {
        let v = self.int(id, what)?;
        u64::try_from(v).map_err(|_| format!("{what} is {v}, not a count"))
    }

    fn items(&self, id: Id, what: &str) -> Result<&[Id], String> {
        match &self.objs[id] {
            Obj::Tuple(v) | Obj::List(v) => Ok(v),
            o => Err(format!("{what} is a {}, not a tuple", o.kind())),
        }
    }

    fn uints(&self, id: Id, what: &str) -> Result<Vec<u64>, String> {
        self.items(id, what)?.iter().map(|&i| self.uint(i, what)).collect()
    }

    fn str(&self, id: Id, what: &str) -> Result<&str, String> {
        match &self.objs[id] {
            Obj::Str(s) => Ok(s),
            o => Err(format!("{what} is a {}, not a str", o.kind())),
        }
    }

    fn pairs_of(&self, items: Vec<Id>) -> Result<Vec<(Id, Id)>, String> {
        if !items.len().is_multiple_of(2) {
            return Err(format!("an odd number of items ({}) for key-value pairs", items.len()));
        }
        Ok(items.chunks_exact(2).map(|c| (c[0], c[1])).collect())
    }

    fn global(&mut self, module: &str, name: &str) -> Result<(), String> {
        let o = resolve_global(module, name)?;
        self.push(o);
        Ok(())
    }

    /// Executes one opcode; Some(object) at STOP.
    fn step(&mut self, op: u8) -> Result<Option<Id>, String> {
        match op {
            0x80 => {
                let v = self.u8()?;
                if v > 5 {
                    return Err(format!("unsupported pickle protocol {v}"));
                }
            }
            0x95 => {
                let n = self.u64()?;
                let remain = (self.data.len() - self.pos) as u64;
                if n > remain {
                    return Err(format!("a frame of {n} bytes but only {remain} remain (truncated or corrupt)"));
                }
            }
            b'.' => return Ok(Some(self.pop()?)),
            b'(' => self.marks.push(self.stack.len()),
            b'0' => {
                if self.stack.len() > self.floor() {
                    self.stack.pop();
                } else {
                    self.marks.pop().ok_or("stack underflow")?;
                }
            }
            b'1' => {
                self.pop_mark()?;
            }
            b'2' => {
                let t = self.top()?;
                self.stack.push(t);
            }
            b'p' => {
                let l = self.text_line()?;
                let k = l.trim().parse::<u64>().map_err(|_| format!("bad memo key {l:?}"))?;
                self.memo_put(k)?;
            }
            b'q' => {
                let k = self.u8()?;
                self.memo_put(u64::from(k))?;
            }
            b'r' => {
                let k = self.u32()?;
                self.memo_put(u64::from(k))?;
            }
            0x94 => {
                let k = self.memo.len() as u64;
                self.memo_put(k)?;
            }
            b'g' => {
                let l = self.text_line()?;
                let k = l.trim().parse::<u64>().map_err(|_| format!("bad memo key {l:?}"))?;
                self.memo_get(k)?;
            }
            b'h' => {
                let k = self.u8()?;
                self.memo_get(u64::from(k))?;
            }
            b'j' => {
                let k = self.u32()?;
                self.memo_get(u64::from(k))?;
            }
            b'}' => self.push(Obj::Dict(Vec::new())),
            b']' => self.push(Obj::List(Vec::new())),
            b')' => self.push(Obj::Tuple(Vec::new())),
            0x8f => self.push(Obj::Set(Vec::new())),
            b'd' => {
                let items = self.pop_mark()?;
                let pairs = self.pairs_of(items)?;
                self.push(Obj::Dict(pairs));
            }
            b'l' => {
                let items = self.pop_mark()?;
                self.push(Obj::List(items));
            }
            b't' => {
                let items = self.pop_mark()?;
                self.push(Obj::Tuple(items));
            }
            0x91 => {
                let items = self.pop_mark()?;
                self.push(Obj::Set(items));
            }
            0x85..=0x87 => {
                let n = usize::from(op - 0x84);
                let mut items = vec![NONE; n];
                for slot in items.iter_mut().rev() {
                    *slot = self.pop()?;
                }
                self.push(Obj::Tuple(items));
            }
            b's' => {
                let v = self.pop()?;
                let k = self.pop()?;
                let d = self.top()?;
                match &mut self.objs[d] {
                    Obj::Dict(p) => p.push((k, v)),
                    o => return Err(format!("SETITEM on a {}, not a dict", o.kind())),
                }
            }
            b'u' => {
                let items = self.pop_mark()?;
                let pairs = self.pairs_of(items)?;
                let d = self.top()?;
                match &mut self.objs[d] {
                    Obj::Dict(p) => p.extend(pairs),
                    o => return Err(format!("SETITEMS on a {}, not a dict", o.kind())),
                }
            }
            b'a' => {
                let v = self.pop()?;
                let l = self.top()?;
                match &mut self.objs[l] {
                    Obj::List(items) => items.push(v),
                    o => return Err(format!("APPEND to a {}, not a list", o.kind())),
                }
            }
            b'e' => {
                let vs = self.pop_mark()?;
                let l = self.top()?;
                match &mut self.objs[l] {
                    Obj::List(items) => items.extend(vs),
                    o => return Err(format!("APPENDS to a {}, not a list", o.kind())),
                }
            }
            0x90 => {
                let vs = self.pop_mark()?;
                let s = self.top()?;
                match &mut self.objs[s] {
                    Obj::Set(items) => items.extend(vs),
                    o => return Err(format!("ADDITEMS to a {}, not a set", o.kind())),
                }
            }
            b'I' => {
                let l = self.text_line()?;
                let o = match l.trim() {
                    "01" => Obj::Bool(true),
                    "00" => Obj::Bool(false),
                    t => match t.parse::<i128>() {
                        Ok(v) => Obj::Int(v),
                        Err(_) if !t.is_empty() && t.strip_prefix('-').unwrap_or(t).bytes().all(|b| b.is_ascii_digit()) => Obj::BigInt,
                        Err(_) => return Err(format!("bad INT {l:?}")),
                    },
                };
                self.push(o);
            }
            b'J' => {
                let v = i32::from_le_bytes(self.array()?);
                self.push(Obj::Int(i128::from(v)));
            }
            b'K' => {
                let v = self.u8()?;
                self.push(Obj::Int(i128::from(v)));
            }
            b'M' => {
                let v = u16::from_le_bytes(self.array()?);
                self.push(Obj::Int(i128::from(v)));
            }
            b'L' => {
                let l = self.text_line()?;
                let t = l.trim().trim_end_matches('L');
                let digits = t.strip_prefix('-').unwrap_or(t);
                if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
                    return Err(format!("bad LONG {l:?}"));
                }
                self.push(t.parse::<i128>().map(Obj::Int).unwrap_or(Obj::BigInt));
            }
            0x8a => {
                let n = self.u8()?;
                let b = self.take(u64::from(n))?;
                self.push(decode_long(b).map(Obj::Int).unwrap_or(Obj::BigInt));
            }
            0x8b => {
                let n = self.len_i32()?;
                let b = self.take(n)?;
                self.push(decode_long(b).map(Obj::Int).unwrap_or(Obj::BigInt));
            }
            b'G' => {
                let v = f64::from_be_bytes(self.array()?);
                self.push(Obj::Float(v));
            }
            b'F' => {
                let l = self.text_line()?;
                let v = l.trim().parse::<f64>().map_err(|_| format!("bad FLOAT {l:?}"))?;
                self.push(Obj::Float(v));
            }
            b'S' => {
                let l = self.line()?;
                let b = unescape_string(l)?;
                self.push(Obj::Str(String::from_utf8_lossy(&b).into_owned()));
            }
            b'T' => {
                let n = self.len_i32()?;
                let b = self.take(n)?;
                self.push(Obj::Str(String::from_utf8_lossy(b).into_owned()));
            }
            b'U' => {
                let n = self.u8()?;
                let b = self.take(u64::from(n))?;
                self.push(Obj::Str(String::from_utf8_lossy(b).into_owned()));
            }
            b'V' => {
                let l = self.line()?;
                self.push(Obj::Str(raw_unicode_escape(l)));
            }
            b'X' | 0x8c | 0x8d => {
                let n = match op {
                    b'X' => u64::from(self.u32()?),
                    0x8c => u64::from(self.u8()?),
                    _ => self.u64()?,
                };
                let b = self.take(n)?;
                self.push(Obj::Str(String::from_utf8_lossy(b).into_owned()));
            }
            b'B' | b'C' | 0x8e | 0x96 => {
                let n = match op {
                    b'B' => u64::from(self.u32()?),
                    b'C' => u64::from(self.u8()?),
                    _ => self.u64()?,
                };
                let b = self.take(n)?;
                self.push(Obj::Bytes(b.to_vec()));
            }
            b'N' => self.stack.push(NONE),
            0x88 => self.stack.push(TRUE),
            0x89 => self.stack.push(FALSE),
            b'c' => {
                let module = self.text_line()?;
                let name = self.text_line()?;
                self.global(&module, &name)?;
            }
            0x93 => {
                let name = self.pop()?;
                let module = self.pop()?;
                let (module, name) = (self.str(module, "STACK_GLOBAL's module")?.to_string(), self.str(name, "STACK_GLOBAL's name")?.to_string());
                self.global(&module, &name)?;
            }
            b'i' => {
                let module = self.text_line()?;
                let name = self.text_line()?;
                let f = resolve_global(&module, &name)?;
                let f = self.alloc(f);
                let args = self.pop_mark()?;
                let r = self.call(f, &args)?;
                self.stack.push(r);
            }
            b'o' => {
                let items = self.pop_mark()?;
                let (&f, args) = items.split_first().ok_or("OBJ without a class")?;
                let r = self.call(f, args)?;
                self.stack.push(r);
            }
            b'R' => {
                let args = self.pop()?;
                let f = self.pop()?;
                let args = self.items(args, "REDUCE's arguments")?.to_vec();
                let r = self.call(f, &args)?;
                self.stack.push(r);
            }
            0x81 | 0x92 => {
                if op == 0x92 {
                    self.pop()?;
                }
                let args = self.pop()?;
                let cls = self.pop()?;
                self.items(args, "NEWOBJ's arguments")?;
                match self.objs[cls] {
                    Obj::Callable(Callable::OrderedDict) => self.push(Obj::Dict(Vec::new())),
                    ref o => return Err(format!("NEWOBJ of a {}: only an OrderedDict can be created so", o.kind())),
                }
            }
            b'b' => {
                self.pop()?;
                let inst = self.top()?;
                match self.objs[inst] {
                    // An OrderedDict's state is its attributes (a state dict's `_metadata`),
                    // a tensor's its Python attributes: neither matters here.
                    Obj::Dict(_) | Obj::Tensor(_) => {}
                    ref o => return Err(format!("BUILD on a {}", o.kind())),
                }
            }
            b'Q' => {
                let pid = self.pop()?;
                let o = self.persistent(pid)?;
                self.push(o);
            }
            b'P' => {
                let l = self.text_line()?;
                return Err(format!("a text persistent id {l:?}: torch.save writes storages as tuples"));
            }
            0x82..=0x84 => return Err("extension registry codes are not supported (they name globals indirectly)".into()),
            0x97 | 0x98 => return Err("out-of-band buffers are not supported".into()),
            _ => return Err("unknown or unsupported opcode".into()),
        }
        Ok(None)
    }

    /// Calls an accepted callable (REDUCE, INST, OBJ): builds the data it stands for.
    fn call(&mut self, f: Id, args: &[Id]) -> Result<Id, String> {
        let c = match &self.objs[f] {
            Obj::Callable(c) => *c,
            Obj::StorageType(_) => return Err("a storage type called: torch.save never does this".into()),
            o => return Err(format!("a {} called, not an accepted callable", o.kind())),
        };
        let arity = |ok: bool, want: &str| if ok { Ok(()) } else { Err(format!("{c:?} called with {} arguments, expected {want}", args.len())) };
        let o = match c {
            Callable::OrderedDict => match args {
                [] => Obj::Dict(Vec::new()),
                [a] => {
                    let pairs = match &self.objs[*a] {
                        Obj::Dict(p) => p.clone(),
                        Obj::List(v) | Obj::Tuple(v) => {
                            let mut pairs = Vec::with_capacity(v.len());
                            for &item in v {
                                match self.items(item, "an OrderedDict item")? {
                                    &[k, v] => pairs.push((k, v)),
                                    _ => return Err("an OrderedDict item is not a key-value pair".into()),
                                }
                            }
                            pairs
                        }
                        o => return Err(format!("OrderedDict of a {}", o.kind())),
                    };
                    Obj::Dict(pairs)
                }
                _ => return Err(format!("OrderedDict called with {} arguments", args.len())),
            },
            Callable::RebuildTensorV2 | Callable::RebuildTensor => {
                match c {
                    Callable::RebuildTensorV2 => arity(args.len() == 6 || args.len() == 7, "6 or 7")?,
                    _ => arity(args.len() == 4, "4")?,
                }
                let storage = match &self.objs[args[0]] {
                    Obj::Storage(s) => (**s).clone(),
                    o => return Err(format!("a tensor's storage is a {}, not a persistent storage", o.kind())),
                };
                let offset = self.uint(args[1], "a tensor's storage offset")?;
                let size = self.uints(args[2], "a tensor's size")?;
                let stride = self.uints(args[3], "a tensor's stride")?;
                if size.len() != stride.len() {
                    return Err(format!("a tensor's size {size:?} and stride {stride:?} differ in length"));
                }
                Obj::Tensor(Box::new(TensorSpec { storage, offset, size, stride }))
            }
            Callable::RebuildParameter | Callable::RebuildParameterWithState => {
                match c {
                    Callable::RebuildParameter => arity(args.len() == 3, "3")?,
                    _ => arity(args.len() == 4, "4")?,
                }
                return match &self.objs[args[0]] {
                    Obj::Tensor(_) => Ok(args[0]),
                    o => Err(format!("a parameter's data is a {}, not a tensor", o.kind())),
                };
            }
            Callable::Size => {
                arity(args.len() == 1, "1")?;
                let dims = self.items(args[0], "torch.Size's argument")?.to_vec();
                for &d in &dims {
                    self.uint(d, "a torch.Size dimension")?;
                }
                Obj::Tuple(dims)
            }
        };
        Ok(self.alloc(o))
    }

    /// `persistent_load`: a storage tuple becomes a [`StorageRef`]; anything else is refused.
    fn persistent(&mut self, pid: Id) -> Result<Obj, String> {
        let items = self.items(pid, "a persistent id")?.to_vec();
        let tag = items.first().map(|&t| self.str(t, "a persistent id's tag")).transpose()?.unwrap_or("");
        if tag != "storage" {
            return Err(format!("persistent id `{tag}`: only tensor storages are supported (a pickled module or other object?)"));
        }
        let want = match self.layout {
            Layout::Zip => 5,
            Layout::Legacy => 6,
        };
        if items.len() != want {
            return Err(format!("a storage persistent id of {} items, expected {want} in this layout", items.len()));
        }
        let elem = match &self.objs[items[1]] {
            Obj::StorageType(e) => *e,
            o => return Err(format!("a storage's type is a {}, not a storage class", o.kind())),
        };
        let key = match &self.objs[items[2]] {
            Obj::Str(s) => s.clone(),
            Obj::Int(v) => v.to_string(),
            o => return Err(format!("a storage's key is a {}", o.kind())),
        };
        self.str(items[3], "a storage's location")?;
        let numel = self.uint(items[4], "a storage's element count")?;
        let mut view = None;
        if self.layout == Layout::Legacy && self.objs[items[5]] != Obj::None {
            let v = self.items(items[5], "a storage's view metadata")?.to_vec();
            let [_, offset, size] = v[..] else { return Err("a storage's view metadata is not (view_key, offset, size)".into()) };
            let (offset, size) = (self.uint(offset, "a storage view's offset")?, self.uint(size, "a storage view's size")?);
            if offset.checked_add(size).is_none_or(|end| end > numel) {
                return Err(format!("storage view [{offset}, +{size}) of storage `{key}` reaches past its {numel} elements"));
            }
            view = Some((offset, size));
        }
        match self.declared.get(&key) {
            Some(&(e, n)) if (e, n) != (elem, numel) => return Err(format!("storage `{key}` declared as {e:?} × {n} and as {elem:?} × {numel}")),
            _ => {
                self.declared.insert(key.clone(), (elem, numel));
            }
        }
        Ok(Obj::Storage(Box::new(StorageRef { key, elem, numel, view })))
    }
}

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
