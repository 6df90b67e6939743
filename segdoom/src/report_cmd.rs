//! `segdoom report`: the thesis' tables and figures from a pipeline
//! directory, written by segdoom-report (its crate docs have the input
//! layout).

use std::path::PathBuf;

/// `segdoom report` arguments.
#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// The pipeline directory: eval/<agent>/<map>-<gt|rt>.csv,
    /// eval/bots/<map>.csv, recordings/<agent>/<map>-<gt|rt>/,
    /// segmenter/<map>.json, memory/<map>-<gt|rt>/*.json (see README.md,
    /// "Reproducing the thesis"). Whatever is missing is reported as missing.
    #[arg(long = "in", value_name = "DIR")]
    input: PathBuf,
    /// Where to write README.md, tables/ and figures/ (created; files there
    /// are replaced).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Tables only: no figures (no Python, recordings read for weapons only).
    #[arg(long)]
    no_figures: bool,
    /// The thesis maps, for the heatmaps' outlines [default: SEGDOOM_MAPS,
    /// else ../shared/maps/segdoom beside the checkout].
    #[arg(long, value_name = "DIR")]
    maps_dir: Option<PathBuf>,
}

/// Runs `segdoom report`.
pub fn report(args: ReportArgs) -> anyhow::Result<()> {
    let job = segdoom_report::ReportJob {
        input: args.input,
        out: args.out,
        no_figures: args.no_figures,
        maps_dir: args.maps_dir,
    };
    let written = segdoom_report::report(&job)?;
    tracing::info!(
        out = %job.out.display(),
        tables = written.tables.len(),
        figures = written.figures.len(),
        missing = written.missing.len(),
        "report written"
    );
    Ok(())
}
