//! The 13-class ground-truth mask from ViZDoom's labels buffer (DESIGN.md
//! section 5, "Semantic classes").
//!
//! Start from class 0; labels-buffer value 1 is Wall; every visible object
//! takes the class of its `object_name` (unknown names stay 0); the *last*
//! label, when it is a `DoomPlayer`, is Self (the agent's own weapon sprite,
//! always drawn last); rows from `status_bar_row` down (the HUD, rows 120-143 at
//! 144 rows) are class 0.

pub use segdoom_common::classes::{CLASS_NAMES, status_bar_row};

/// Class id of Wall.
pub const WALL: u8 = 1;
/// Class id of a living player other than the agent.
pub const DOOM_PLAYER: u8 = 11;
/// Class id of the agent's own sprite.
pub const SELF: u8 = 12;

/// The class of a ViZDoom object name (0 for unknown objects).
pub fn class_of(object_name: &str) -> u8 {
    CLASS_NAMES[2..12].iter().position(|&n| n == object_name).map_or(0, |i| i as u8 + 2)
}

/// Builds the mask into `out` (same size as `labels_buffer`). `labels` are the
/// state's `(value, object_name)` pairs in ViZDoom's order.
pub fn build_mask<S: AsRef<str>>(labels_buffer: &[u8], width: usize, labels: &[(u8, S)], out: &mut [u8]) {
    // One lookup per pixel: labels-buffer value -> class.
    let mut lut = [0u8; 256];
    lut[1] = WALL;
    for (i, (value, name)) in labels.iter().enumerate() {
        let name = name.as_ref();
        lut[*value as usize] = if i + 1 == labels.len() && name == "DoomPlayer" { SELF } else { class_of(name) };
    }
    for (o, &v) in out.iter_mut().zip(labels_buffer) {
        *o = lut[v as usize];
    }
    let height = labels_buffer.len() / width.max(1);
    let hud = status_bar_row(height) * width;
    if hud < out.len() {
        out[hud..].fill(0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classes_self_rule_and_hud() {
        assert_eq!(class_of("Shotgun"), 8);
        assert_eq!(class_of("DeadDoomPlayer"), 10);
        assert_eq!(class_of("Zombieman"), 0);
        // 6 rows of 2: walls, a clip (value 7), two players (9, 20), HUD.
        let lb = [1, 1, 7, 0, 9, 9, 20, 20, 1, 7, 20, 1];
        let mut out = [99; 12];
        build_mask(&lb, 2, &[(7, "Clip"), (9, "DoomPlayer"), (20, "DoomPlayer")], &mut out);
        assert_eq!(out, [1, 1, 6, 0, 11, 11, 12, 12, 1, 6, 0, 0], "last DoomPlayer is Self, row 5 is HUD");
        build_mask(&lb, 2, &[(7, "Clip"), (20, "DoomPlayer"), (9, "BulletPuff")], &mut out);
        assert_eq!(&out[4..8], &[4, 4, 11, 11], "Self only when the last label is a DoomPlayer");
    }
}
