//! The thesis action set (DESIGN.md section 5, "Actions"): 18 combinations of
//! `[ATTACK, MOVE_FORWARD, MOVE_LEFT, MOVE_RIGHT, TURN_RIGHT, TURN_LEFT]`, in
//! this exact order. No attack while moving, no backward, no no-op.

/// The buttons, in the order of every action vector.
pub const BUTTONS: [&str; 6] = ["ATTACK", "MOVE_FORWARD", "MOVE_LEFT", "MOVE_RIGHT", "TURN_RIGHT", "TURN_LEFT"];

const A: u8 = 1 << 0;
const F: u8 = 1 << 1;
const ML: u8 = 1 << 2;
const MR: u8 = 1 << 3;
const TR: u8 = 1 << 4;
const TL: u8 = 1 << 5;

/// Action index to pressed buttons (bit i = `BUTTONS[i]`).
pub const ACTIONS: [u8; 18] = [
    A,
    TL,
    TR,
    MR,
    MR | TL,
    MR | TR,
    ML,
    ML | TL,
    ML | TR,
    F,
    F | TL,
    F | TR,
    F | MR,
    F | MR | TL,
    F | MR | TR,
    F | ML,
    F | ML | TL,
    F | ML | TR,
];

/// The button vector ViZDoom's `make_action` takes for action `index`.
pub fn buttons(index: usize) -> Option<[f64; 6]> {
    let bits = *ACTIONS.get(index)?;
    Some(std::array::from_fn(|i| f64::from((bits >> i) & 1)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_matches_the_thesis() {
        assert_eq!(buttons(0), Some([1., 0., 0., 0., 0., 0.]));
        assert_eq!(buttons(1), Some([0., 0., 0., 0., 0., 1.]), "1 is TURN_LEFT");
        assert_eq!(buttons(9), Some([0., 1., 0., 0., 0., 0.]), "9 is MOVE_FORWARD");
        assert_eq!(buttons(17), Some([0., 1., 1., 0., 1., 0.]), "17 is F+ML+TR");
        assert_eq!(buttons(18), None);
        let mut seen = std::collections::HashSet::new();
        assert!(ACTIONS.iter().all(|a| seen.insert(*a)), "no duplicates");
        assert!(ACTIONS.iter().all(|&a| a & A == 0 || a == A), "no attack while moving");
    }
}
