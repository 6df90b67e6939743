//! The frags table: mean, standard error, median and max of an eval CSV's
//! frags beside the thesis' means; a CSV that is not there, or that is not
//! an eval CSV, is a missing cell.
//!
//! Missing frag cells are named "<label> <gt|rt> on <map>" (the file
//! suffix, and `gt` for the RGB agent too), as `frags::table` names them
//! today; `MissingCell::cell`'s doc gives "PPO SS RT on Map 2".

use super::*;

#[test]
fn a_cell_is_the_summary_of_its_eval_csv_beside_the_thesis_mean() {
    let f = Fixture::new();
    f.eval_csv("eval/ss/map2-gt.csv", &[(10.0, 500, 0.5), (14.0, 510, 0.5), (12.0, 520, 0.5), (20.0, 530, 0.5)]);
    let r = f.report();
    // Mean 14, sample variance 56/3 over 4 episodes, median (12 + 14) / 2.
    let row = r.row("frags", &[("agent", "ss"), ("map", "map2"), ("input", "gt")]);
    assert_eq!(row["episodes"], "4");
    assert_eq!(row["frags_mean"], "14.0000");
    assert_eq!(row["frags_stderr"], format!("{:.4}", (56.0f64 / 3.0 / 4.0).sqrt()));
    assert_eq!(row["frags_stderr"], "2.1602");
    assert_eq!(row["frags_median"], "13.00");
    assert_eq!(row["frags_max"], "20");
    assert_eq!(row["thesis_frags_mean"], "15.26");
    assert_eq!(row["status"], "ok");
    // Markdown: one column per thesis frag map, Map 2 filled.
    let md = r.md_row("frags", &["PPO SS", "GT"]);
    assert_eq!(md[2..], ["missing · thesis 15.20", "14.00 ± 2.16 (4) · thesis 15.26", "missing · thesis 9.13"]);
    assert!(r.written.missing.iter().all(|m| m.cell != "PPO SS gt on Map 2"), "{:#?}", r.written.missing);
}

#[test]
fn the_bots_row_and_the_rgb_agent_without_an_rt_row() {
    let f = Fixture::new();
    f.eval_csv("eval/bots/map3.csv", &[(7.0, 100, 0.0), (9.0, 100, 0.0)]);
    f.eval_csv("eval/rgb/map1.csv", &[(1.0, 100, 0.0)]); // not an eval/<agent>/<map>-gt.csv name
    f.eval_csv("eval/rgb/map1-gt.csv", &[(16.0, 100, 0.0)]);
    let r = f.report();
    let bots = r.row("frags", &[("agent", "bots"), ("map", "map3")]);
    assert_eq!(
        (&*bots["input"], &*bots["episodes"], &*bots["frags_mean"], &*bots["thesis_frags_mean"]),
        ("bots", "2", "8.0000", "7.56")
    );
    assert_eq!(bots["frags_stderr"], "1.0000");
    let md = r.md_row("frags", &["best ZCajun bot", "—"]);
    assert_eq!(md[2..], ["missing · thesis 9.75", "missing · thesis 13.88", "8.00 ± 1.00 (2) · thesis 7.56"]);
    // One episode: no spread.
    let rgb = r.row("frags", &[("agent", "rgb"), ("map", "map1")]);
    assert_eq!((&*rgb["input"], &*rgb["frags_mean"], &*rgb["frags_stderr"]), ("gt", "16.0000", "0.0000"));
    assert_eq!(r.md_row("frags", &["PPO RGB", "—"])[2], "16.00 ± 0.00 (1) · thesis 15.25");
    // RGB sees no masks: no RT row and no RT cell missing.
    assert!(r.csv("frags").iter().all(|row| !(row["agent"] == "rgb" && row["input"] == "rt")));
    assert!(r.written.missing.iter().all(|m| !m.cell.starts_with("PPO RGB rt")));
    // Rows: the bots, then the thesis' agents in DESIGN.md's order (RGB once).
    let md = r.text("tables/frags.md");
    let firsts: Vec<_> = md
        .lines()
        .filter(|l| l.starts_with("| ") && !l.starts_with("| agent"))
        .map(|l| l.split(" | ").take(2).collect::<Vec<_>>().join(" "))
        .collect();
    assert_eq!(
        firsts,
        [
            "| best ZCajun bot —",
            "| PPO RGB —",
            "| PPO SS GT",
            "| PPO SS RT",
            "| PPO SS(4) GT",
            "| PPO SS(4) RT",
            "| PPO RGB+SS GT",
            "| PPO RGB+SS RT"
        ]
    );
}

#[test]
fn a_csv_that_is_not_there_is_a_missing_cell_with_its_path() {
    let f = Fixture::new();
    f.eval_csv("eval/ss/map3-gt.csv", &[(9.0, 100, 0.5)]);
    let r = f.report();
    assert_eq!(r.why("frags", "PPO SS rt on Map 3"), "eval/ss/map3-rt.csv: not found");
    r.assert_noted("frags", "PPO SS rt on Map 3");
    assert_eq!(r.why("frags", "best ZCajun bot on Map 1"), "eval/bots/map1.csv: not found");
    r.assert_noted("frags", "best ZCajun bot on Map 1");
    assert_eq!(r.why("frags", "PPO RGB gt on Map 2"), "eval/rgb/map2-gt.csv: not found");
    let row = r.row("frags", &[("agent", "ss"), ("map", "map3"), ("input", "rt")]);
    assert_eq!(row["status"], "missing: not found");
    assert_eq!((&*row["episodes"], &*row["frags_mean"], &*row["thesis_frags_mean"]), ("", "", "7.79"));
    assert_eq!(r.md_row("frags", &["PPO SS", "RT"])[4], "missing · thesis 7.79");
    // Every cell of the table is either there or missing: 3 bots, 3 RGB, 18 others.
    assert_eq!(r.csv("frags").len(), 24);
    assert_eq!(r.written.missing.iter().filter(|m| m.table == "frags").count(), 23);
}

#[test]
fn a_malformed_csv_is_a_missing_cell_with_what_is_wrong() {
    let f = Fixture::new();
    f.put("eval/ss/map1-gt.csv", "episode,deaths\n0,3\n");
    f.put("eval/ss/map1-rt.csv", "episode,frags\n");
    f.put("eval/ss/map2-gt.csv", "\n\n");
    f.put("eval/ss/map2-rt.csv", "episode,frags\n0,many\n1,NaN\n2,inf\n");
    f.put("eval/ss/map3-gt.csv", [0xff, 0xfe, 0x00, 0x9c, b'\n']);
    std::fs::create_dir_all(f.input().join("eval/ss/map3-rt.csv")).unwrap();
    let r = f.report();
    assert_eq!(r.why("frags", "PPO SS gt on Map 1"), "eval/ss/map1-gt.csv: no \"frags\" column");
    assert_eq!(r.why("frags", "PPO SS rt on Map 1"), "eval/ss/map1-rt.csv: no episodes in it");
    assert_eq!(r.why("frags", "PPO SS gt on Map 2"), "eval/ss/map2-gt.csv: empty file");
    assert_eq!(r.why("frags", "PPO SS rt on Map 2"), "eval/ss/map2-rt.csv: no episodes in it");
    assert!(r.why("frags", "PPO SS gt on Map 3").starts_with("eval/ss/map3-gt.csv: cannot read it: "));
    assert!(r.why("frags", "PPO SS rt on Map 3").starts_with("eval/ss/map3-rt.csv: cannot read it: "));
    for cell in ["PPO SS gt on Map 1", "PPO SS rt on Map 1", "PPO SS gt on Map 2", "PPO SS gt on Map 3"] {
        r.assert_noted("frags", cell);
    }
    // The CSV keeps the reason (quoted: it has quotes) and no numbers.
    let row = r.row("frags", &[("agent", "ss"), ("map", "map1"), ("input", "gt")]);
    assert_eq!(row["status"], "missing: no \"frags\" column");
    assert_eq!((&*row["frags_mean"], &*row["frags_max"]), ("", ""));
    assert_eq!(
        r.md_row("frags", &["PPO SS", "GT"])[2..],
        ["missing · thesis 15.20", "missing · thesis 15.26", "missing · thesis 9.13"]
    );
}

#[test]
fn rows_that_do_not_parse_are_left_out_of_the_mean() {
    let f = Fixture::new();
    f.put("eval/ss4/map1-gt.csv", "episode,frags\n0,4\n1,oops\n2,\n3,8\n4,NaN\n\n5,6\n");
    let r = f.report();
    let row = r.row("frags", &[("agent", "ss4"), ("map", "map1"), ("input", "gt")]);
    assert_eq!((&*row["episodes"], &*row["frags_mean"], &*row["frags_median"]), ("3", "6.0000", "6.00"));
    assert_eq!(row["frags_max"], "8");
}

#[test]
fn alternative_map_1_textures_get_a_column_only_when_there_is_a_csv() {
    let f = Fixture::new();
    let r = f.report();
    assert!(r.csv("frags").iter().all(|row| ["map1", "map2", "map3"].contains(&&*row["map"])));
    assert_eq!(
        r.text("tables/frags.md").lines().find(|l| l.starts_with("| agent")).unwrap(),
        "| agent | input | Map 1 | Map 2 | Map 3 |"
    );

    f.eval_csv("eval/rgb-ss/map1-alt-wall-rt.csv", &[(19.0, 100, 0.8), (21.0, 100, 0.8)]);
    let r = f.report();
    let header = r.text("tables/frags.md").lines().find(|l| l.starts_with("| agent")).unwrap().to_string();
    assert_eq!(header, "| agent | input | Map 1 | Map 2 | Map 3 | Map 1 (alt. wall) |");
    let row = r.row("frags", &[("agent", "rgb-ss"), ("map", "map1-alt-wall"), ("input", "rt")]);
    assert_eq!((&*row["frags_mean"], &*row["thesis_frags_mean"], &*row["status"]), ("20.0000", "", "ok"));
    assert_eq!(r.md_row("frags", &["PPO RGB+SS", "RT"])[5], "20.00 ± 1.00 (2) · thesis —");
    // The other agents' cells on it are missing; the bots' is not (they ran on Maps 1-3).
    assert_eq!(r.why("frags", "PPO SS gt on Map 1 (alt. wall)"), "eval/ss/map1-alt-wall-gt.csv: not found");
    assert_eq!(r.md_row("frags", &["best ZCajun bot", "—"])[5], "— (bots ran on Maps 1-3)");
    assert!(r.written.missing.iter().all(|m| m.cell != "best ZCajun bot on Map 1 (alt. wall)"));
    assert!(r.csv("frags").iter().all(|row| !(row["agent"] == "bots" && row["map"] == "map1-alt-wall")));
}

#[test]
fn an_unknown_agent_has_rows_without_thesis_numbers_only_when_it_has_a_csv() {
    let f = Fixture::new();
    f.eval_csv("eval/ppo-x/map2-rt.csv", &[(3.0, 100, 0.1), (5.0, 100, 0.1)]);
    std::fs::create_dir_all(f.input().join("eval/empty-agent")).unwrap();
    f.put("recordings/rec-only/readme.txt", "no CSVs");
    let r = f.report();
    let row = r.row("frags", &[("agent", "ppo-x"), ("map", "map2"), ("input", "rt")]);
    assert_eq!((&*row["frags_mean"], &*row["thesis_frags_mean"], &*row["status"]), ("4.0000", "", "ok"));
    assert_eq!(r.md_row("frags", &["ppo-x", "RT"])[3], "4.00 ± 1.00 (2) · thesis —");
    assert_eq!(r.why("frags", "ppo-x gt on Map 2"), "eval/ppo-x/map2-gt.csv: not found");
    assert!(r.csv("frags").iter().all(|row| row["agent"] != "empty-agent" && row["agent"] != "rec-only"));
    assert!(r.written.missing.iter().all(|m| !m.cell.starts_with("empty-agent") && !m.cell.starts_with("rec-only")));
}
