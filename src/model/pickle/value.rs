//! The values the restricted unpickler builds: plain Python data, the accepted globals
//! as Rust rules ([`resolve_global`]), storage references and tensor views.

use super::ACCEPTED_GLOBALS;
use candle_core::DType;

/// An index into the machine's object arena.
pub(super) type Id = usize;
pub(super) const NONE: Id = 0;
pub(super) const TRUE: Id = 1;
pub(super) const FALSE: Id = 2;

/// A storage's element type, from its storage class (`torch.FloatStorage` …).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Elem {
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
    pub(super) fn from_storage(name: &str) -> Option<Elem> {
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

    pub(super) fn size(self) -> usize {
        match self {
            Elem::F64 | Elem::I64 => 8,
            Elem::F32 | Elem::I32 => 4,
            Elem::F16 | Elem::BF16 | Elem::I16 => 2,
            Elem::I8 | Elem::U8 | Elem::Bool => 1,
        }
    }

    /// The candle dtype it becomes (the signed integers narrower than 64 bits widen to I64,
    /// bools become U8 0/1).
    pub(super) fn dtype(self) -> DType {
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
pub(super) enum Callable {
    OrderedDict,
    RebuildTensorV2,
    RebuildTensor,
    RebuildParameter,
    RebuildParameterWithState,
    Size,
}

/// A storage a persistent id refers to.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct StorageRef {
    pub(super) key: String,
    pub(super) elem: Elem,
    /// The root storage's element count.
    pub(super) numel: u64,
    /// A legacy storage view: (element offset, element count) into the root storage.
    pub(super) view: Option<(u64, u64)>,
}

/// A tensor as `_rebuild_tensor_v2` describes it: a strided view of a storage.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct TensorSpec {
    pub(super) storage: StorageRef,
    pub(super) offset: u64,
    pub(super) size: Vec<u64>,
    pub(super) stride: Vec<u64>,
}

/// An object of the pickle machine. Containers hold arena ids, so shared objects stay shared.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Obj {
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
    pub(super) fn kind(&self) -> &'static str {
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
pub(super) enum Layout {
    Zip,
    Legacy,
}

/// Resolves a global, refusing every one outside [`ACCEPTED_GLOBALS`].
pub(super) fn resolve_global(module: &str, name: &str) -> Result<Obj, String> {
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

