//! The one error type of the kernels. The binding layer maps each variant to a Python
//! exception (see `bindings/mod.rs`); nothing here knows about Python.

use std::path::PathBuf;

/// Everything a kernel can refuse or fail at.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An argument has the wrong shape, range or content. `name` is the argument's name as
    /// the caller spells it, so the message points at what to fix.
    #[error("{name}: {message}")]
    InvalidArgument { name: String, message: String },

    /// A file exists but is not what it should be (truncated, foreign, corrupt).
    #[error("{}: {message}", path.display())]
    Format { path: PathBuf, message: String },

    /// The operating system refused a read or write.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// An iterative method could not produce a meaningful answer (e.g. too few
    /// correspondences left in ICP).
    #[error("{0}")]
    Numerical(String),
}

impl Error {
    /// Shorthand for [`Error::InvalidArgument`].
    pub fn invalid(name: impl Into<String>, message: impl Into<String>) -> Self {
        Error::InvalidArgument { name: name.into(), message: message.into() }
    }

    /// Shorthand for [`Error::Format`].
    pub fn format(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Error::Format { path: path.into(), message: message.into() }
    }

    /// Shorthand for [`Error::Io`].
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
}

pub type Result<T> = std::result::Result<T, Error>;

/// Checks that every value is finite, naming the argument otherwise.
pub fn require_finite<'a>(name: &str, values: impl IntoIterator<Item = &'a f64>) -> Result<()> {
    for (i, v) in values.into_iter().enumerate() {
        if !v.is_finite() {
            return Err(Error::invalid(name, format!("must be finite, found {v} at flat index {i}")));
        }
    }
    Ok(())
}
