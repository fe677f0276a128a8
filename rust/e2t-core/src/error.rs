//! The one error of e2t-core's argument checks: an argument that does not fit, said in
//! words. Used by [`condition`](crate::condition), [`muscle`](crate::muscle),
//! [`tendon`](crate::tendon), [`track`](crate::track) and [`window`](crate::window).
//!
//! Numerical outcomes are not errors (a QP that could not be solved is a
//! [`Status`](crate::boxqp::Status)). The errors that carry more than a message keep
//! their own types: [`ResampleError`](crate::resample::ResampleError),
//! [`BloscError`](crate::blosc::BloscError) and
//! [`ChecksumError`](crate::checksum::ChecksumError).

use std::fmt;

/// A bad argument; its message names the argument and what was expected.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Error {
    /// Lengths or shapes of the arrays passed do not agree.
    Shape(String),
    /// A value outside its domain: a parameter out of range, a non-finite input, an
    /// index past its array, a request too large to hold.
    Invalid(String),
}

impl Error {
    /// The message, without the variant.
    pub fn message(&self) -> &str {
        match self {
            Error::Shape(m) | Error::Invalid(m) => m,
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.message())
    }
}

impl std::error::Error for Error {}

/// `Err(Error::Shape(msg))`.
pub(crate) fn bad_shape<T>(msg: impl Into<String>) -> Result<T, Error> {
    Err(Error::Shape(msg.into()))
}

/// `Err(Error::Invalid(msg))`.
pub(crate) fn invalid<T>(msg: impl Into<String>) -> Result<T, Error> {
    Err(Error::Invalid(msg.into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_message_is_the_display() {
        let e: Result<(), Error> = bad_shape("x: length 2, expected 3");
        let e = e.unwrap_err();
        assert_eq!(e, Error::Shape("x: length 2, expected 3".into()));
        assert_eq!(e.to_string(), "x: length 2, expected 3");
        let e: Result<(), Error> = invalid(format!("dt must be > 0, got {}", -1.0));
        assert_eq!(e.unwrap_err().message(), "dt must be > 0, got -1");
    }
}
