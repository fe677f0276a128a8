//! placeholder, filled in by the boxqp work
