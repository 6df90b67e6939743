//! Bakes the virtualenv's interpreter into this crate (`SEGDOOM_PYTHON_EXE`,
//! which draws the figures; see segdoom-build).

fn main() {
    segdoom_build::link_runtime();
}
