//! Helpers of the command-line tests: the library tests' helpers (`tests/common`), and the
//! binary and the repository root, which only this package knows.

// Each test binary uses only some of these.
#![allow(dead_code, unused_imports)]

use std::path::Path;
use std::process::Command;

#[path = "../../../tests/common/mod.rs"]
mod shared;

pub use shared::*;

/// The `owas` binary of this build.
pub fn owas() -> Command {
    Command::new(env!("CARGO_BIN_EXE_owas"))
}

/// The repository root, where the shipped configs, bags, models and fixtures are.
pub fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("cli/ has a parent")
}
