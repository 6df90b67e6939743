//! The weapons table: shotgun and pistol shares of the steps with either,
//! from the recordings' capture frames (complete episodes) or else the eval
//! CSV's shotgun_share; a cell with neither, or with both malformed, is
//! missing with the reasons of both.

use super::*;

#[test]
fn a_recording_gives_the_shares_of_its_complete_episodes() {
    let f = Fixture::new();
    // Complete episodes: 5 shotgun, 2 pistol, 2 unarmed steps; the
    // incomplete episode (4 pistol steps) is left out.
    let weapons: [(u32, bool, &[f32]); 3] =
        [(0, true, &[3.0, 3.0, 3.0, 2.0]), (0, true, &[3.0, 3.0, 2.0, 0.0, 0.0]), (1, false, &[2.0; 4])];
    write_recording(&f.input().join("recordings/ss/map1-gt"), &weapons);
    // The CSV gives way to the recording.
    f.eval_csv("eval/ss/map1-gt.csv", &[(1.0, 100, 0.0)]);
    let r = f.report();
    let row = r.row("weapons", &[("agent", "ss"), ("map", "map1"), ("input", "gt")]);
    assert_eq!((&*row["shotgun_pct"], &*row["pistol_pct"]), ("71.43", "28.57"));
    assert_eq!((&*row["steps"], &*row["source"], &*row["status"]), ("9", "recording", "ok"));
    assert_eq!((&*row["thesis_shotgun_pct"], &*row["thesis_pistol_pct"]), ("78", "22"));
    assert_eq!(r.md_row("weapons", &["PPO SS", "Map 1, gt"])[2..], ["71", "29", "78", "22", "9", "recording"]);
    assert!(r.written.missing.iter().all(|m| m.cell != "PPO SS on Map 1, gt"));
}

#[test]
fn a_recording_of_incomplete_episodes_only_counts_them_all() {
    let f = Fixture::new();
    let weapons: [(u32, bool, &[f32]); 2] = [(0, false, &[3.0, 2.0]), (1, false, &[2.0, 2.0, 0.0])];
    write_recording(&f.input().join("recordings/rgb-ss/map3-rt"), &weapons);
    let r = f.report();
    let row = r.row("weapons", &[("agent", "rgb-ss"), ("map", "map3"), ("input", "rt")]);
    assert_eq!((&*row["shotgun_pct"], &*row["pistol_pct"], &*row["steps"]), ("25.00", "75.00", "5"));
    assert_eq!((&*row["thesis_shotgun_pct"], &*row["source"]), ("62", "recording"));
}

#[test]
fn without_a_recording_the_eval_csv_gives_shares_weighted_by_length() {
    let f = Fixture::new();
    f.eval_csv("eval/rgb/map3-gt.csv", &[(1.0, 100, 0.5), (2.0, 300, 0.9)]);
    let r = f.report();
    // (0.5 * 100 + 0.9 * 300) / 400.
    let row = r.row("weapons", &[("agent", "rgb"), ("map", "map3"), ("input", "gt")]);
    assert_eq!((&*row["shotgun_pct"], &*row["pistol_pct"], &*row["steps"]), ("80.00", "20.00", "400"));
    assert_eq!((&*row["source"], &*row["thesis_shotgun_pct"], &*row["thesis_pistol_pct"]), ("csv", "74", "26"));
    // RGB sees no masks: its cells name no input.
    assert_eq!(r.md_row("weapons", &["PPO RGB", "Map 3"])[2..], ["80", "20", "74", "26", "400", "csv"]);
}

#[test]
fn a_csv_without_lengths_averages_its_episodes() {
    let f = Fixture::new();
    f.put("eval/ss/map3-rt.csv", "episode,shotgun_share\n0,0.2\n1,0.6\n");
    let r = f.report();
    let row = r.row("weapons", &[("agent", "ss"), ("map", "map3"), ("input", "rt")]);
    assert_eq!((&*row["shotgun_pct"], &*row["pistol_pct"], &*row["source"]), ("40.00", "60.00", "csv"));
    assert_eq!(row["status"], "ok");
}

#[test]
fn a_recording_without_weapon_steps_falls_back_to_the_csv() {
    let f = Fixture::new();
    write_recording(&f.input().join("recordings/ss4/map1-gt"), &[(0, true, &[0.0, 0.0, 0.0])]);
    f.eval_csv("eval/ss4/map1-gt.csv", &[(1.0, 40, 0.25), (2.0, 120, 0.8)]);
    write_recording(&f.input().join("recordings/ss4/map3-rt"), &[(0, true, &[0.0, 0.0])]);
    let r = f.report();
    // (0.25 * 40 + 0.8 * 120) / 160.
    let row = r.row("weapons", &[("agent", "ss4"), ("map", "map1"), ("input", "gt")]);
    assert_eq!((&*row["shotgun_pct"], &*row["pistol_pct"], &*row["steps"]), ("66.25", "33.75", "160"));
    assert_eq!(row["source"], "csv");
    assert_eq!(
        r.why("weapons", "PPO SS(4) on Map 3, rt"),
        "the recording has no pistol or shotgun steps; eval/ss4/map3-rt.csv: not found"
    );
    r.assert_noted("weapons", "PPO SS(4) on Map 3, rt");
}

#[test]
fn a_thesis_cell_without_any_input_is_missing_with_both_reasons() {
    let f = Fixture::new();
    let r = f.report();
    assert_eq!(r.why("weapons", "PPO SS(4) on Map 3, gt"), "no recording; eval/ss4/map3-gt.csv: not found");
    r.assert_noted("weapons", "PPO SS(4) on Map 3, gt");
    assert_eq!(r.why("weapons", "PPO RGB on Map 1"), "no recording; eval/rgb/map1-gt.csv: not found");
    r.assert_noted("weapons", "PPO RGB on Map 1");
    assert_eq!(r.md_row("weapons", &["PPO RGB", "Map 1"])[2..], ["missing", "missing", "79", "21", "", ""]);
    let row = r.row("weapons", &[("agent", "ss4"), ("map", "map3"), ("input", "gt")]);
    assert_eq!(row["status"], "missing: no recording; eval/ss4/map3-gt.csv: not found");
    assert_eq!((&*row["shotgun_pct"], &*row["thesis_shotgun_pct"]), ("", "70"));
    // Every thesis cell is missing, nothing else is; the recurrent agents
    // are rows that say they are not reproduced, not missing cells.
    assert_eq!(r.written.missing.iter().filter(|m| m.table == "weapons").count(), 20);
    let rows = r.csv("weapons");
    assert_eq!(rows.len(), 24);
    let rppo = r.row("weapons", &[("agent", "RPPO(1, SS)"), ("map", "map3")]);
    assert_eq!((&*rppo["thesis_shotgun_pct"], &*rppo["thesis_pistol_pct"]), ("56", "44"));
    assert_eq!(rppo["status"], "not reproduced: segdoom trains PPO, not the thesis' recurrent PPO");
}

#[test]
fn cells_the_thesis_did_not_report_come_after_its_rows() {
    let f = Fixture::new();
    f.eval_csv("eval/ss/map2-gt.csv", &[(1.0, 10, 0.3)]);
    write_recording(&f.input().join("recordings/other/map1-rt"), &[(0, true, &[3.0, 2.0, 2.0, 2.0])]);
    let r = f.report();
    let rows = r.csv("weapons");
    assert_eq!(rows.len(), 26);
    let ours: Vec<_> = rows[20..22].iter().map(|r| (&*r["agent"], &*r["map"], &*r["input"])).collect();
    assert_eq!(ours, [("ss", "map2", "gt"), ("other", "map1", "rt")]);
    assert_eq!(
        (&*rows[20]["shotgun_pct"], &*rows[20]["thesis_shotgun_pct"], &*rows[20]["status"]),
        ("30.00", "", "ok")
    );
    assert_eq!(r.md_row("weapons", &["other", "Map 1, rt"])[2..], ["25", "75", "", "", "4", "recording"]);
    assert!(rows[22..].iter().all(|r| r["agent"].starts_with("RPPO(")));
}

#[test]
fn a_malformed_recording_or_csv_is_a_missing_cell_with_what_is_wrong() {
    let f = Fixture::new();
    let bad = f.put("recordings/ss/map3-gt/eval-0000.mcap", "not an mcap file");
    std::fs::create_dir_all(f.input().join("recordings/rgb-ss/map1-gt")).unwrap();
    let empty = f.input().join("recordings/rgb-ss/map1-gt");
    f.put("eval/rgb-ss/map1-rt.csv", "frags,length\n3,100\n");
    f.eval_csv("eval/ss/map1-rt.csv", &[]);
    f.put("eval/ss4/map1-rt.csv", "");
    let r = f.report();
    assert_eq!(
        r.why("weapons", "PPO SS on Map 3, gt"),
        format!(
            "{}: not an MCAP file (it starts with \"6e6f7420616e206d\", MCAP files start with 894d434150300d0a); \
             eval/ss/map3-gt.csv: not found",
            bad.display()
        )
    );
    assert_eq!(
        r.why("weapons", "PPO RGB+SS on Map 1, gt"),
        format!("no .mcap files in {}; eval/rgb-ss/map1-gt.csv: not found", empty.display())
    );
    assert_eq!(
        r.why("weapons", "PPO RGB+SS on Map 1, rt"),
        "no recording; eval/rgb-ss/map1-rt.csv: no \"shotgun_share\" column"
    );
    assert_eq!(r.why("weapons", "PPO SS on Map 1, rt"), "no recording; eval/ss/map1-rt.csv: no episodes");
    assert_eq!(r.why("weapons", "PPO SS(4) on Map 1, rt"), "no recording; eval/ss4/map1-rt.csv: empty file");
    for cell in ["PPO SS on Map 3, gt", "PPO RGB+SS on Map 1, gt", "PPO RGB+SS on Map 1, rt", "PPO SS on Map 1, rt"] {
        r.assert_noted("weapons", cell);
    }
    let row = r.row("weapons", &[("agent", "rgb-ss"), ("map", "map1"), ("input", "rt")]);
    assert_eq!(row["status"], "missing: no recording; eval/rgb-ss/map1-rt.csv: no \"shotgun_share\" column");
    assert_eq!((&*row["shotgun_pct"], &*row["steps"], &*row["source"]), ("", "", ""));
}

#[test]
fn a_recording_cut_short_is_read_up_to_its_last_whole_chunk() {
    let f = Fixture::new();
    // Only the MCAP magic: no frames.
    f.put("recordings/ss/map3-rt/eval-0000.mcap", b"\x89MCAP0\r\n");
    // Whole recordings cut: inside their one chunk (an eighth kept), and
    // after it (half kept).
    let steps = [3.0f32, 3.0, 2.0, 3.0].repeat(50);
    for (agent, keep) in [("rgb", 2), ("ss4", 8)] {
        let dir = f.input().join(format!("recordings/{agent}/map3-gt"));
        write_recording(&dir, &[(0, true, &steps)]);
        let file = dir.join("eval-0000.mcap");
        let bytes = std::fs::read(&file).unwrap();
        std::fs::write(&file, &bytes[..bytes.len() * keep / 16]).unwrap();
    }
    let r = f.report();
    let rec = |rel: &str| f.input().join(rel).display().to_string();
    assert_eq!(
        r.why("weapons", "PPO SS on Map 3, rt"),
        format!("{}: no capture frames; eval/ss/map3-rt.csv: not found", rec("recordings/ss/map3-rt"))
    );
    r.assert_noted("weapons", "PPO SS on Map 3, rt");
    assert_eq!(
        r.why("weapons", "PPO RGB on Map 3"),
        format!("{}: no capture frames; eval/rgb/map3-gt.csv: not found", rec("recordings/rgb/map3-gt"))
    );
    let row = r.row("weapons", &[("agent", "ss4"), ("map", "map3"), ("input", "gt")]);
    assert_eq!((&*row["shotgun_pct"], &*row["pistol_pct"], &*row["steps"]), ("75.00", "25.00", "200"));
    assert_eq!((&*row["source"], &*row["status"]), ("recording", "ok"));
}
