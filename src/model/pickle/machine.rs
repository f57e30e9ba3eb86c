//! The pickle virtual machine: the opcodes of protocols 0–5, interpreted over an arena
//! of [`Obj`]s; it never calls anything a file names (globals resolve through
//! [`resolve_global`]).

use super::value::*;
use std::collections::HashMap;

/// An opcode's name for messages.
pub(super) fn opcode_name(op: u8) -> &'static str {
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
pub(super) fn decode_long(bytes: &[u8]) -> Option<i128> {
    if bytes.len() > 16 {
        return None;
    }
    let fill = if bytes.last().is_some_and(|b| b & 0x80 != 0) { 0xff } else { 0 };
    let mut buf = [fill; 16];
    buf[..bytes.len()].copy_from_slice(bytes);
    Some(i128::from_le_bytes(buf))
}

/// Unescapes a protocol-0 `STRING` argument: a Python repr of a byte string.
pub(super) fn unescape_string(line: &[u8]) -> Result<Vec<u8>, String> {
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
pub(super) fn raw_unicode_escape(line: &[u8]) -> String {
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
pub(super) struct Machine<'a> {
    pub(super) data: &'a [u8],
    pub(super) pos: usize,
    /// Where `data` starts in the file (for messages).
    pub(super) base: usize,
    /// What `data` is, for messages (`archive/data.pkl`; empty for the file itself).
    pub(super) part: String,
    pub(super) layout: Layout,
    pub(super) objs: Vec<Obj>,
    pub(super) stack: Vec<Id>,
    pub(super) marks: Vec<usize>,
    pub(super) memo: HashMap<u64, Id>,
    /// Every storage a persistent id declared: key → (element type, element count).
    pub(super) declared: HashMap<String, (Elem, u64)>,
}

impl<'a> Machine<'a> {
    pub(super) fn new(data: &'a [u8], base: usize, part: &str, layout: Layout) -> Self {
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
    pub(super) fn run(&mut self) -> Result<Id, String> {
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

    pub(super) fn take(&mut self, n: u64) -> Result<&'a [u8], String> {
        let remain = self.data.len() - self.pos;
        if n > remain as u64 {
            return Err(format!("it declares {n} bytes but only {remain} remain (truncated or corrupt)"));
        }
        let s = &self.data[self.pos..self.pos + n as usize];
        self.pos += n as usize;
        Ok(s)
    }

    pub(super) fn array<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let s = self.take(N as u64)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    pub(super) fn u8(&mut self) -> Result<u8, String> {
        Ok(self.array::<1>()?[0])
    }

    pub(super) fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    pub(super) fn len_i32(&mut self) -> Result<u64, String> {
        let n = i32::from_le_bytes(self.array()?);
        u64::try_from(n).map_err(|_| format!("negative length {n}"))
    }

    pub(super) fn u64(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    /// A protocol-0 argument: the bytes up to the next newline.
    pub(super) fn line(&mut self) -> Result<&'a [u8], String> {
        let rest = &self.data[self.pos..];
        let n = rest.iter().position(|&b| b == b'\n').ok_or("truncated: its argument has no end of line")?;
        self.pos += n + 1;
        Ok(&rest[..n])
    }

    pub(super) fn text_line(&mut self) -> Result<String, String> {
        Ok(String::from_utf8_lossy(self.line()?).into_owned())
    }

    pub(super) fn alloc(&mut self, o: Obj) -> Id {
        self.objs.push(o);
        self.objs.len() - 1
    }

    pub(super) fn push(&mut self, o: Obj) {
        let id = self.alloc(o);
        self.stack.push(id);
    }

    pub(super) fn floor(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }

    pub(super) fn pop(&mut self) -> Result<Id, String> {
        if self.stack.len() <= self.floor() {
            return Err("stack underflow".into());
        }
        Ok(self.stack.pop().unwrap_or(NONE))
    }

    pub(super) fn top(&self) -> Result<Id, String> {
        if self.stack.len() <= self.floor() {
            return Err("stack underflow".into());
        }
        Ok(self.stack[self.stack.len() - 1])
    }

    pub(super) fn pop_mark(&mut self) -> Result<Vec<Id>, String> {
        let m = self.marks.pop().ok_or("no MARK to pop to")?;
        Ok(self.stack.split_off(m))
    }

    pub(super) fn memo_get(&mut self, key: u64) -> Result<(), String> {
        let id = *self.memo.get(&key).ok_or_else(|| format!("memo entry {key} was never stored"))?;
        self.stack.push(id);
        Ok(())
    }

    pub(super) fn memo_put(&mut self, key: u64) -> Result<(), String> {
        let id = self.top()?;
        self.memo.insert(key, id);
        Ok(())
    }

    pub(super) fn int(&self, id: Id, what: &str) -> Result<i128, String> {
        match &self.objs[id] {
            Obj::Int(v) => Ok(*v),
            Obj::Bool(b) => Ok(i128::from(*b)),
            Obj::BigInt => Err(format!("{what} is an integer too large")),
            o => Err(format!("{what} is a {}, not an int", o.kind())),
        }
    }

    pub(super) fn uint(&self, id: Id, what: &str) -> Result<u64, String> {
        let v = self.int(id, what)?;
        u64::try_from(v).map_err(|_| format!("{what} is {v}, not a count"))
    }

    pub(super) fn items(&self, id: Id, what: &str) -> Result<&[Id], String> {
        match &self.objs[id] {
            Obj::Tuple(v) | Obj::List(v) => Ok(v),
            o => Err(format!("{what} is a {}, not a tuple", o.kind())),
        }
    }

    pub(super) fn uints(&self, id: Id, what: &str) -> Result<Vec<u64>, String> {
        self.items(id, what)?.iter().map(|&i| self.uint(i, what)).collect()
    }

    pub(super) fn str(&self, id: Id, what: &str) -> Result<&str, String> {
        match &self.objs[id] {
            Obj::Str(s) => Ok(s),
            o => Err(format!("{what} is a {}, not a str", o.kind())),
        }
    }

    pub(super) fn pairs_of(&self, items: Vec<Id>) -> Result<Vec<(Id, Id)>, String> {
        if !items.len().is_multiple_of(2) {
            return Err(format!("an odd number of items ({}) for key-value pairs", items.len()));
        }
        Ok(items.chunks_exact(2).map(|c| (c[0], c[1])).collect())
    }

    pub(super) fn global(&mut self, module: &str, name: &str) -> Result<(), String> {
        let o = resolve_global(module, name)?;
        self.push(o);
        Ok(())
    }

    /// Executes one opcode; Some(object) at STOP.
    pub(super) fn step(&mut self, op: u8) -> Result<Option<Id>, String> {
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
    pub(super) fn call(&mut self, f: Id, args: &[Id]) -> Result<Id, String> {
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
    pub(super) fn persistent(&mut self, pid: Id) -> Result<Obj, String> {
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

