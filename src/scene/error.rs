//! Scene-loading errors: every message names the file, and the line and field where there is one.

use std::fmt;
use std::path::{Path, PathBuf};

/// A problem found while reading or validating a scene file or one of its assets.
///
/// `file` is the file at fault (the scene file, or a texture/mesh it names); `line` and
/// `field` point into the scene file when the problem is tied to one entry.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneError {
    /// The file the problem is in (a scene, texture or mesh path).
    pub file: PathBuf,
    /// 1-based line in the scene file, when known.
    pub line: Option<usize>,
    /// The offending field (`materials[2].texture`, `walls[0].points`), when known.
    pub field: Option<String>,
    /// What is wrong, in plain words.
    pub message: String,
}

impl SceneError {
    /// An error about a whole file (unreadable, too large, not a mesh...).
    pub fn file(file: &Path, message: impl Into<String>) -> Self {
        Self { file: file.to_path_buf(), line: None, field: None, message: message.into() }
    }
}

impl fmt::Display for SceneError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(line) = self.line {
            write!(f, ":{line}")?;
        }
        write!(f, ": ")?;
        if let Some(field) = &self.field {
            write!(f, "field `{field}`: ")?;
        }
        write!(f, "{}", self.message)
    }
}

impl std::error::Error for SceneError {}

/// Maps byte offsets in a scene file's text to 1-based line numbers.
#[derive(Debug, Clone)]
pub struct LineIndex {
    starts: Vec<usize>,
}

impl LineIndex {
    /// Indexes the line starts of `text`.
    pub fn new(text: &str) -> Self {
        let mut starts = vec![0];
        starts.extend(text.match_indices('\n').map(|(i, _)| i + 1));
        Self { starts }
    }

    /// The 1-based line holding byte `offset`.
    pub fn line(&self, offset: usize) -> usize {
        match self.starts.binary_search(&offset) {
            Ok(i) => i + 1,
            Err(i) => i,
        }
    }
}
