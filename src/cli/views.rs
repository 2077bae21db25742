//! `swarm plot` and `swarm replay`: what is made and checked from finished runs.

use super::{InvalidInput, output_dir};
use std::path::PathBuf;

/// The arguments of `swarm plot`.
#[derive(clap::Args)]
pub struct PlotArgs {
    /// Run directories (each with trajectory.csv and summary.json); several are overlaid.
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// Where to write the SVGs (default: the run directory; required for several runs).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// `swarm plot`: every figure, and one run's replay page.
pub fn plot(a: PlotArgs) -> anyhow::Result<()> {
    let runs = a.runs;
    for r in &runs {
        if !r.join("trajectory.csv").is_file() {
            return Err(InvalidInput(format!("{}: not a run directory (no trajectory.csv)", r.display())).into());
        }
    }
    // An overlay is a figure of its own: it must not overwrite a run's figures with others' lines.
    let out = match (a.out, &runs[..]) {
        (Some(out), _) => out,
        (None, [one]) => one.clone(),
        (None, _) => {
            return Err(InvalidInput(format!(
                "{} runs overlaid need --out DIR: by default the figures go into the run directory, which holds one run's own",
                runs.len()
            ))
            .into());
        }
    };
    output_dir("--out", &out)?;
    for f in crate::views::plot::write_figures(&runs, &out)? {
        println!("{}", f.display());
    }
    // One run's replay page, into --out; an overlay leaves the runs' own pages as they are.
    if let [run] = &runs[..]
        && run.join("scenario.toml").is_file()
    {
        let page = out.join("replay.html");
        crate::views::page::write_replay(run, &page)?;
        println!("{}", page.display());
    }
    Ok(())
}

/// The arguments of `swarm replay`.
#[derive(clap::Args)]
pub struct ReplayArgs {
    /// A run directory written by `swarm run` or `swarm sweep`.
    run: PathBuf,
}

/// `swarm replay`: reruns a run directory and says whether the outputs are identical.
pub fn replay(a: ReplayArgs) -> anyhow::Result<()> {
    let run = a.run;
    if let Some(why) = crate::views::replay::not_replayable(&run) {
        return Err(InvalidInput(why).into());
    }
    match crate::views::replay::replay(&run)? {
        None => {
            println!("{}: replay identical", run.display());
            Ok(())
        }
        Some(d) => Err(anyhow::anyhow!("{}: replay differs: {d}", run.display())),
    }
}
