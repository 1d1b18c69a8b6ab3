//! The command line's subcommands that are more than a call into the library.

pub mod collect;
pub mod sweep;

pub(crate) use super::whole;
