//! placeholder, filled in by the tendon work
