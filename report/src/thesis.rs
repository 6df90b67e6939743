//! The thesis' agents, maps and numbers, as printed in it (DESIGN.md
//! section 5 collects them): every table puts ours beside these.

/// An agent directory under eval/ and what the thesis calls it.
pub(crate) struct Agent {
    /// Its directory under eval/ and recordings/.
    pub(crate) dir: &'static str,
    /// The thesis' name for it.
    pub(crate) label: &'static str,
    /// Whether it acts on masks (so has an RT column).
    pub(crate) masks: bool,
}

/// In DESIGN.md section 5's row order.
pub(crate) const AGENTS: [Agent; 4] = [
    Agent { dir: "rgb", label: "PPO RGB", masks: false },
    Agent { dir: "ss", label: "PPO SS", masks: true },
    Agent { dir: "ss4", label: "PPO SS(4)", masks: true },
    Agent { dir: "rgb-ss", label: "PPO RGB+SS", masks: true },
];

/// The thesis maps (segdoom_common::maps::THESIS_MAPS names) and the thesis'
/// labels for them.
pub(crate) const MAPS: [(&str, &str); 5] = [
    ("map1", "Map 1"),
    ("map1-alt-wall", "Map 1 (alt. wall)"),
    ("map1-alt-all", "Map 1 (alt. wall & floor)"),
    ("map2", "Map 2"),
    ("map3", "Map 3"),
];

/// The maps the thesis scored frags on (DESIGN.md section 5, fig:eval-box).
pub(crate) const FRAG_MAPS: [&str; 3] = ["map1", "map2", "map3"];

/// The thesis' label of `map`; an unknown map is its own label.
pub(crate) fn map_label(map: &str) -> String {
    MAPS.iter().find(|(m, _)| *m == map).map_or_else(|| map.to_string(), |(_, l)| (*l).to_string())
}

/// Ground-truth or predicted masks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Input {
    Gt,
    Rt,
}

impl Input {
    /// How file and directory names say it.
    pub(crate) fn suffix(self) -> &'static str {
        match self {
            Self::Gt => "gt",
            Self::Rt => "rt",
        }
    }
    /// How the tables say it.
    pub(crate) fn label(self) -> &'static str {
        match self {
            Self::Gt => "GT",
            Self::Rt => "RT",
        }
    }
}

/// Mean frags over 400 episodes, DESIGN.md section 5: (agent, [GT; 3], [RT; 3])
/// for Map 1, 2, 3; `None` where the thesis has no number (RGB sees no masks).
/// (agent, GT means on Maps 1-3, RT means when the agent sees masks).
type ThesisFrags = (&'static str, [f64; 3], Option<[f64; 3]>);

pub(crate) const THESIS_FRAGS: [ThesisFrags; 4] = [
    ("rgb", [15.25, 17.71, 8.64], None),
    ("ss", [15.20, 15.26, 9.13], Some([14.99, 13.88, 7.79])),
    ("ss4", [15.07, 17.11, 10.90], Some([15.49, 16.50, 10.27])),
    ("rgb-ss", [19.32, 21.53, 9.74], Some([19.15, 21.50, 9.95])),
];

/// The best ZCajun bot's mean frags over 4,000 bot-only episodes (DESIGN.md section 5).
pub(crate) const THESIS_BOTS: [f64; 3] = [9.75, 13.88, 7.56];

/// The thesis' mean frags of `agent` on `map`, if it has one.
pub(crate) fn thesis_frags(agent: &str, map: &str, input: Input) -> Option<f64> {
    let i = FRAG_MAPS.iter().position(|m| *m == map)?;
    let (_, gt, rt) = THESIS_FRAGS.iter().find(|(a, _, _)| *a == agent)?;
    match input {
        Input::Gt => gt.get(i).copied(),
        Input::Rt => rt.and_then(|r| r.get(i).copied()),
    }
}

/// Thesis tab:wpn-usage, in its row order: (agent, map, input, shotgun %,
/// pistol %); shares over pistol + shotgun steps. The RGB agent's rows have
/// no gt/rt (its input has no masks): they are the `gt` cells here.
pub(crate) const THESIS_WEAPONS: [(&str, &str, Input, u32, u32); 20] = [
    ("rgb", "map1", Input::Gt, 79, 21),
    ("rgb", "map1-alt-wall", Input::Gt, 77, 23),
    ("rgb", "map1-alt-all", Input::Gt, 79, 21),
    ("rgb", "map3", Input::Gt, 74, 26),
    ("rgb-ss", "map1", Input::Gt, 83, 17),
    ("rgb-ss", "map1", Input::Rt, 83, 17),
    ("rgb-ss", "map1-alt-wall", Input::Rt, 83, 17),
    ("rgb-ss", "map1-alt-wall", Input::Gt, 83, 17),
    ("rgb-ss", "map1-alt-all", Input::Rt, 82, 18),
    ("rgb-ss", "map1-alt-all", Input::Gt, 82, 18),
    ("rgb-ss", "map3", Input::Gt, 62, 38),
    ("rgb-ss", "map3", Input::Rt, 62, 38),
    ("ss", "map1", Input::Gt, 78, 22),
    ("ss", "map1", Input::Rt, 76, 24),
    ("ss", "map3", Input::Gt, 72, 28),
    ("ss", "map3", Input::Rt, 72, 28),
    ("ss4", "map1", Input::Gt, 71, 29),
    ("ss4", "map1", Input::Rt, 72, 28),
    ("ss4", "map3", Input::Gt, 70, 30),
    ("ss4", "map3", Input::Rt, 69, 31),
];

/// The thesis' recurrent agents (tab:wpn-usage), which segdoom does not train.
pub(crate) const THESIS_RPPO_WEAPONS: [(&str, &str, u32, u32); 4] = [
    ("RPPO(1, SS)", "map1", 36, 64),
    ("RPPO(1, SS)", "map3", 56, 44),
    ("RPPO(1, SS, 2xDR)", "map1", 66, 34),
    ("RPPO(1, SS, 2xDR)", "map3", 59, 41),
];

/// Thesis tab:iou-cmp: (map, thesis row name, mIoU, per class in
/// CLASS_NAMES order; NaN where the class never appeared).
pub(crate) const THESIS_IOU: [(&str, &str, f64, [f64; 13]); 5] = [
    ("map1", "1", 0.846, [0.994, 0.979, 0.657, 0.703, 0.326, 0.380, 0.294, 0.667, 0.552, 0.676, 0.803, 0.753, 0.957]),
    (
        "map1-alt-wall",
        "1w",
        0.777,
        [0.983, 0.944, 0.622, 0.526, 0.155, 0.388, 0.274, 0.706, 0.560, 0.654, 0.770, 0.622, 0.955],
    ),
    (
        "map1-alt-all",
        "1wf",
        0.717,
        [0.982, 0.945, 0.635, 0.341, 0.085, 0.370, 0.241, 0.673, 0.536, 0.612, 0.779, 0.607, 0.954],
    ),
    (
        "map2",
        "2",
        0.693,
        [0.982, 0.970, 0.558, 0.509, 0.112, 0.236, f64::NAN, 0.445, 0.160, 0.416, 0.720, 0.666, 0.967],
    ),
    (
        "map3",
        "3",
        0.683,
        [0.981, 0.908, 0.510, 0.290, 0.032, 0.320, 0.117, f64::NAN, 0.260, 0.583, 0.550, 0.662, 0.952],
    ),
];

/// Thesis tab:mem-cmp's columns, and which codec bench row is ours for each:
/// (column, kind, codec, source).
pub(crate) const MEMORY_COLUMNS: [(&str, &str, &str, &str); 5] = [
    ("RGB", "rgb", "raw", "segdoom"),
    ("RGB (RLE)", "rgb", "numpy rle", "thesis"),
    ("SS", "mask", "raw", "segdoom"),
    ("SS (RLE)", "mask", "numpy rle", "thesis"),
    ("SS (RLE-EX)", "mask", "numpy rle-ex", "thesis"),
];

/// Thesis tab:mem-cmp as printed: (map, input, the five columns' cells).
pub(crate) const THESIS_MEMORY: [(&str, Input, [&str; 5]); 6] = [
    ("map1", Input::Gt, ["11GB", "17GB (156.8%)", "3.6GB (33.3%)", "151MB (1.4%)", "126MB (1.2%)"]),
    ("map1", Input::Rt, ["11GB", "17GB (156.6%)", "3.6GB (33.3%)", "135MB (1.3%)", "113MB (1.0%)"]),
    ("map2", Input::Gt, ["11GB", "16GB (150.8%)", "3.5GB (33.3%)", "172MB (1.6%)", "143MB (1.4%)"]),
    ("map2", Input::Rt, ["11GB", "16GB (150.6%)", "3.5GB (33.3%)", "155MB (1.5%)", "129MB (1.2%)"]),
    ("map3", Input::Gt, ["11GB", "16GB (141.6%)", "3.7GB (33.3%)", "137MB (1.2%)", "114MB (1.0%)"]),
    ("map3", Input::Rt, ["11GB", "16GB (140.3%)", "3.7GB (33.3%)", "145MB (1.3%)", "121MB (1.1%)"]),
];

/// Frames in the thesis' 20 episodes without frame skip: "95K to 100K
/// samples" per map (thesis, tab:iou-cmp's text), and 11 GB of 256x144 RGB
/// (110,592 B a frame) is ~99.5K frames. Our per-frame bytes are scaled to it.
pub(crate) const THESIS_FRAMES_20_EPISODES: f64 = 100_000.0;
