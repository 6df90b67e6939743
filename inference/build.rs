//! Bakes the virtualenv and torch library paths into this crate's binaries (see segdoom-build).

fn main() {
    segdoom_build::link_runtime();
}
