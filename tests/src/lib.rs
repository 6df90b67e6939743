//! Whole-system tests of segdoom live in `tests/tests/`; this library holds
//! nothing but their shared helpers.
