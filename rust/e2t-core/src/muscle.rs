//! placeholder, filled in by the muscle work
